"""The stage registry: every `Stage` declared in `stages/`, in dependency order."""

from __future__ import annotations

import functools
import importlib
from graphlib import CycleError, TopologicalSorter

import stages
from pipeline.stage import Stage
from schemas.specs import GROUP_STAGE, SPECS

SOURCE_GROUP = "source"


@functools.cache
def all_stages() -> tuple[Stage, ...]:
    """All registered stages, ordered so that every stage comes after what it reads."""
    found: dict[str, Stage] = {}
    for module_name in stages.STAGE_MODULES:
        module = importlib.import_module(f"stages.{module_name}")
        declared = getattr(module, "STAGES", None) or [module.STAGE]
        for s in declared:
            if s.name in found:
                raise RuntimeError(f"stage {s.name!r} declared twice (stages.{module_name})")
            for name in s.writes + s.optional_writes:
                if name not in SPECS:
                    raise RuntimeError(
                        f"stage {s.name!r} writes {name!r}, which schemas/specs.py does not declare"
                    )
            found[s.name] = s
    graph = {name: producers(s) for name, s in found.items()}
    try:
        order = list(TopologicalSorter(graph).static_order())
    except CycleError as e:
        raise RuntimeError(f"stage dependencies form a cycle: {e.args[1]}") from None
    return tuple(found[n] for n in order if n in found)


def producers(stage: Stage) -> set[str]:
    """Names of the stages whose arrays `stage` reads."""
    return {GROUP_STAGE[g] for g in stage.upstream_groups if g != SOURCE_GROUP and g in GROUP_STAGE} - {
        stage.name
    }


def stage_by_name(name: str) -> Stage:
    for s in all_stages():
        if s.name == name:
            return s
    raise KeyError(f"no stage {name!r}; stages: {', '.join(s.name for s in all_stages())}")


def downstream_of(name: str) -> set[str]:
    """`name` and every stage that depends on it, directly or not."""
    out = {name}
    for s in all_stages():
        if producers(s) & out:
            out.add(s.name)
    return out
