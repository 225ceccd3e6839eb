"""The success-rate intervals against published values."""

import math

import pytest

from pipeline.eval.intervals import t_interval, wilson


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [
        # Wilson 95% intervals as tabulated by Newcombe (1998), Table I, method 3
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
    ],
)
def test_wilson_matches_newcombe(k, n, low, high):
    lo, hi = wilson(k, n)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_wilson_is_symmetric_and_stays_in_unit_interval():
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(1 - hi) and lo == pytest.approx(0.2366, abs=1e-4)
    assert wilson(10, 10)[1] == 1.0 and wilson(0, 10)[0] == 0.0 and wilson(10, 10)[0] < 0.75
    assert all(math.isnan(v) for v in wilson(0, 0))
    with pytest.raises(ValueError, match="11 successes out of 10"):
        wilson(11, 10)


def test_t_interval_of_three_seeds():
    lo, hi = t_interval([0.5, 0.6, 0.7])
    half = 4.302653 * 0.1 / math.sqrt(3)  # t(0.975, 2 dof) * sd / sqrt(n)
    assert lo == pytest.approx(0.6 - half, abs=1e-6) and hi == pytest.approx(0.6 + half, abs=1e-6)
    assert t_interval([0.4]) == (0.4, 0.4)
