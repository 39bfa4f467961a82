"""The level reader's model options: what a row's summary reads."""

from __future__ import annotations

import pytest
import torch

from labpour.vision.level import strips
from labpour.vision.level.model import LevelNet, LevelOptions

LIQUID_PROBABILITY_CHANNEL = 4


def logits_with_probability(model: LevelNet, x: torch.Tensor, probability: float) -> torch.Tensor:
    x = x.clone()
    x[:, LIQUID_PROBABILITY_CHANNEL] = probability
    with torch.no_grad():
        return model.eval()(x)


@pytest.mark.parametrize("column_stem", [False, True])
def test_a_reader_that_leaves_the_liquid_probability_out_does_not_read_it(column_stem: bool) -> None:
    torch.manual_seed(0)
    x = torch.randn(2, strips.CHANNELS, strips.ROWS, strips.COLUMNS)
    blind = LevelNet(options=LevelOptions(liquid_probability=False, column_stem=column_stem))
    assert torch.equal(logits_with_probability(blind, x, 0.0), logits_with_probability(blind, x, 1.0))
    reading = LevelNet(options=LevelOptions(liquid_probability=True, column_stem=column_stem))
    assert not torch.allclose(logits_with_probability(reading, x, 0.0), logits_with_probability(reading, x, 1.0))


def test_the_column_stem_reads_how_a_row_is_arranged_not_only_its_summary() -> None:
    """Two strips whose rows hold the same values in every column group, arranged differently across the columns
    (a line straight across the wall against one that zigzags): a row's summary cannot tell them apart, the
    column stem can."""
    torch.manual_seed(0)
    group = strips.COLUMNS // 4
    straight = torch.zeros(1, strips.CHANNELS, strips.ROWS, strips.COLUMNS)
    straight[:, 3] = 1.0  # inside the image
    zigzag = straight.clone()
    for row in range(40, 80):
        straight[:, :3, row, ::group] = 1.0  # the first column of each group, in every row
        zigzag[:, :3, row, (row % 2) * (group // 2) :: group] = 1.0  # the first or the middle column, row by row
    plain = LevelNet(options=LevelOptions(column_stem=False)).eval()
    stem = LevelNet(options=LevelOptions(column_stem=True)).eval()
    with torch.no_grad():
        assert torch.allclose(plain(straight), plain(zigzag), atol=1e-6)
        assert not torch.allclose(stem(straight), stem(zigzag), atol=1e-4)
