"""LevelNet: scores every row of a wall strip (:mod:`.strips`) as the place of the liquid line.

Each row is summarised across the wall first: the mean colour and the SDE's liquid probability of the
far wall in four groups of neighbouring columns (the middle of the wall and its sides refract
differently) and their spread across the row, plus the share of the row inside the image. A stack of dilated
1-D convolutions along the height (receptive field about 60 rows) then compares each row with those
above and below it. The output is one logit per row; their softmax is the distribution of the fill
height over the rows. Summarising before convolving keeps the model small enough to train on a CPU
in minutes.

Two options change what a row's summary holds (:class:`LevelOptions`): ``liquid_probability=False`` leaves the
SDE's liquid probability out (the strip still carries it; the model does not read it), and ``column_stem=True``
adds a small 2-D convolution over rows and columns before the summary, whose mean and maximum over the row join
it: on the rectified wall the liquid line is straight across the columns, while reflections and the lines of
the near wall and the background cross the strip as curves.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from labpour.vision.level.strips import COLUMNS

COLUMN_GROUPS = 4
INSIDE_CHANNEL = 3  # strips.CHANNELS: 0-2 colour, 3 inside the image, 4 liquid probability
COLUMN_STEM_CHANNELS = 16


@dataclass(frozen=True)
class LevelOptions:
    liquid_probability: bool = True
    column_stem: bool = False

    @property
    def read_channels(self) -> int:
        """Strip channels summarised per row: the colour, and the liquid probability when read."""
        return INSIDE_CHANNEL + int(self.liquid_probability)

    @property
    def row_features(self) -> int:
        stem = 2 * COLUMN_STEM_CHANNELS if self.column_stem else 0
        return self.read_channels * COLUMN_GROUPS + self.read_channels + 1 + stem

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def read_channels(strips: torch.Tensor, options: LevelOptions) -> torch.Tensor:
    """The channels a row summary reads: colour (and the liquid probability), not the inside flag."""
    parts = [strips[:, :INSIDE_CHANNEL]]
    if options.liquid_probability:
        parts.append(strips[:, INSIDE_CHANNEL + 1 :])
    return torch.cat(parts, dim=1)


def row_features(read: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    """The row summary of the channels read (N × C × ROWS × COLUMNS, :func:`read_channels`) and the inside flag
    (N × 1 × ROWS × COLUMNS): N × (C × COLUMN_GROUPS + C + 1) × ROWS."""
    n, c, rows, _ = read.shape
    groups = read.reshape(n, c, rows, COLUMN_GROUPS, COLUMNS // COLUMN_GROUPS).mean(dim=4)
    groups = groups.permute(0, 1, 3, 2).reshape(n, c * COLUMN_GROUPS, rows)
    spread = read.std(dim=3)
    return torch.cat([groups, spread, inside.mean(dim=3)], dim=1)


class _DilatedBlock(nn.Module):
    def __init__(self, channels: int, dilation: int, dropout: float) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv1d(channels, channels, 3, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm1d(channels),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Conv1d(channels, channels, 1, bias=False),
            nn.BatchNorm1d(channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


class _ColumnStem(nn.Module):
    """Two 2-D convolutions over rows × columns of the strip (colour and inside flag, and the liquid probability
    when read), then each output channel's mean and maximum over a row."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        c = COLUMN_STEM_CHANNELS
        self.body = nn.Sequential(
            nn.Conv2d(in_channels, c, (5, 3), padding=(2, 1), bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, padding=1, bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.body(x)
        return torch.cat([y.mean(dim=3), y.amax(dim=3)], dim=1)


class LevelNet(nn.Module):
    def __init__(self, channels: int = 48, dropout: float = 0.2, options: LevelOptions = LevelOptions()) -> None:
        super().__init__()
        self.options = options
        self.column_stem = _ColumnStem(options.read_channels + 1) if options.column_stem else None
        self.stem = nn.Sequential(
            nn.Conv1d(options.row_features, channels, 5, padding=2, bias=False),
            nn.BatchNorm1d(channels),
            nn.ReLU(inplace=True),
        )
        self.rows = nn.Sequential(*[_DilatedBlock(channels, d, dropout) for d in (1, 2, 4, 8, 16, 1)])
        self.head = nn.Conv1d(channels, 1, 1)

    def forward(self, strips: torch.Tensor) -> torch.Tensor:
        """``strips``: N × CHANNELS × ROWS × COLUMNS → N × ROWS logits."""
        read, inside = read_channels(strips, self.options), strips[:, INSIDE_CHANNEL : INSIDE_CHANNEL + 1]
        features = row_features(read, inside)
        if self.column_stem is not None:
            features = torch.cat([features, self.column_stem(torch.cat([read, inside], dim=1))], dim=1)
        logits: torch.Tensor = self.head(self.rows(self.stem(features))).squeeze(1)
        return logits


class LevelEnsemble(nn.Module):
    """Members trained alike from different seeds; their row logits are averaged. One member's gross misreadings
    (a strong secondary line taken for the level) rarely agree with another's, so the average is steadier."""

    def __init__(self, members: list[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, strips: torch.Tensor) -> torch.Tensor:
        logits: torch.Tensor = torch.stack([member(strips) for member in self.members]).mean(dim=0)
        return logits
