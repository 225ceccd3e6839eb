"""How online features name the parameter that made a store unusable for rollouts (no store needed)."""

from __future__ import annotations

from pipeline.consumers.online import _parameters_using
from stages.cluster import STAGE, Params


def test_the_parameters_whose_default_would_drop_the_read_are_named():
    assert _parameters_using(STAGE, Params(motion_cut=0.5, seed=3), "motion/moving") == [
        ("motion_cut", 0.5, 1.0)
    ]
    # k_max back at its default (8) alone would clash with k_min 9: not a fix, and no error either
    assert _parameters_using(STAGE, Params(k_min=9, k_max=9, motion_cut=0.2), "motion/moving") == [
        ("motion_cut", 0.2, 1.0)
    ]
    assert _parameters_using(STAGE, Params(), "motion/moving") == []  # not read at all
    assert _parameters_using(STAGE, Params(seed=3), "background/keep") == []  # read whatever the parameters
