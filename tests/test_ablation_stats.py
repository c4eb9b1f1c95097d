"""The ablation's rule for calling a difference an effect, with literal values."""

from __future__ import annotations

import pytest

from benchmarks.ablation import effect


def test_difference_must_exceed_the_sum_of_the_spreads():
    # means 0.20 and 0.15: difference -0.05; stds 0.01 and 0.01 -> spread 0.02: an effect
    diff, spread, real = effect([0.19, 0.20, 0.21], [0.14, 0.15, 0.16])
    assert diff == pytest.approx(-0.05) and spread == pytest.approx(0.02) and real
    # same means, seeds spread by 0.05 each: not an effect
    diff, spread, real = effect([0.15, 0.20, 0.25], [0.10, 0.15, 0.20])
    assert diff == pytest.approx(-0.05) and spread == pytest.approx(0.10) and not real
    with pytest.raises(ValueError, match="at least 2 seeds"):
        effect([0.1], [0.2, 0.3])
