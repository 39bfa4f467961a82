"""LevelNet: scores every row of a wall strip (:mod:`.strips`) as the place of the liquid line.

Each row is summarised across the wall first: the mean colour and the SDE's liquid probability of the
far wall in four groups of neighbouring columns (the middle of the wall and its sides refract
differently) and their spread across the row, plus the share of the row inside the image. A stack of dilated
1-D convolutions along the height (receptive field about 60 rows) then compares each row with those
above and below it. The output is one logit per row; their softmax is the distribution of the fill
height over the rows. Summarising before convolving keeps the model small enough to train on a CPU
in minutes.
"""

from __future__ import annotations

import torch
from torch import nn

from labpour.vision.level.strips import COLUMNS

COLUMN_GROUPS = 4
INSIDE_CHANNEL = 3  # strips.CHANNELS: 0-2 colour, 3 inside the image, 4 liquid probability
READ_CHANNELS = 4
ROW_FEATURES = READ_CHANNELS * COLUMN_GROUPS + READ_CHANNELS + 1


def row_features(strips: torch.Tensor) -> torch.Tensor:
    """N × CHANNELS × ROWS × COLUMNS → N × ROW_FEATURES × ROWS."""
    read = torch.cat([strips[:, :INSIDE_CHANNEL], strips[:, INSIDE_CHANNEL + 1 :]], dim=1)
    n, c, rows, _ = read.shape
    groups = read.reshape(n, c, rows, COLUMN_GROUPS, COLUMNS // COLUMN_GROUPS).mean(dim=4)
    groups = groups.permute(0, 1, 3, 2).reshape(n, c * COLUMN_GROUPS, rows)
    spread = read.std(dim=3)
    inside = strips[:, INSIDE_CHANNEL : INSIDE_CHANNEL + 1].mean(dim=3)
    return torch.cat([groups, spread, inside], dim=1)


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


class LevelNet(nn.Module):
    def __init__(self, channels: int = 48, dropout: float = 0.2) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv1d(ROW_FEATURES, channels, 5, padding=2, bias=False), nn.BatchNorm1d(channels), nn.ReLU(inplace=True)
        )
        self.rows = nn.Sequential(*[_DilatedBlock(channels, d, dropout) for d in (1, 2, 4, 8, 16, 1)])
        self.head = nn.Conv1d(channels, 1, 1)

    def forward(self, strips: torch.Tensor) -> torch.Tensor:
        """``strips``: N × CHANNELS × ROWS × COLUMNS → N × ROWS logits."""
        logits: torch.Tensor = self.head(self.rows(self.stem(row_features(strips)))).squeeze(1)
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
