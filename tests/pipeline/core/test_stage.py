"""The Stage declaration: which of its reads a stage's parameters use."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from pipeline.core.stage import Stage


@dataclass(frozen=True)
class P:
    cue: bool = False


def _stage(**kw) -> Stage:
    return Stage(
        "s",
        P,
        ("a/x",),
        ("s/out",),
        lambda p, inputs, state: {},
        optional_reads=("b/cue", "c/mask"),
        fit_reads=("a/x", "b/cue"),
        **kw,
    )


def test_without_the_hook_every_optional_read_is_used():
    s = _stage()
    assert s.optional_used(P()) == ("b/cue", "c/mask")
    assert s.inputs(P()) == ("a/x", "b/cue", "c/mask")


def test_optional_reads_the_parameters_ignore_are_left_out_of_chunks_and_fit():
    s = _stage(uses_optional=lambda p: ("c/mask", "b/cue") if p.cue else ("c/mask",))
    assert s.chunk_inputs(P()) == ("a/x", "c/mask") and s.fit_inputs(P()) == ("a/x",)
    assert s.chunk_inputs(P(cue=True)) == ("a/x", "b/cue", "c/mask")  # declared order
    assert s.fit_inputs(P(cue=True)) == ("a/x", "b/cue")
    assert s.upstream_groups == {"a", "b", "c"}  # the registry's order: whatever the parameters


def test_a_hook_naming_an_undeclared_read_is_refused():
    s = _stage(uses_optional=lambda p: ("d/other",))
    with pytest.raises(RuntimeError, match=r"stage 's': uses_optional names \['d/other'\]"):
        s.optional_used(P())
