"""Built-in simulated demonstration datasets (MuJoCo, offline, seeded) with GT instance masks.

`generate(name, root, seed=..., episodes=... | images=...)` writes a LeRobot v3.0
dataset (or MCAP files) plus ``<root>/soft_ground_truth.zarr`` and a contact sheet;
see pipeline/builtin/writer.py for the layout and resumption.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Any

# MuJoCo fixes its GL backend at import; every generator module is imported through this package.
os.environ.setdefault("MUJOCO_GL", "egl")

from pipeline.builtin.errors import BuiltinError

# dataset name -> generator module (pipeline.builtin.<module>)
GENERATORS: dict[str, str] = {
    "mw_hammer": "mw_hammer",
    "mw_hammer_mcap": "mw_hammer_mcap",
    "mw_hammer_hdf5": "mw_hammer_hdf5",
    "mw_hammer_replay": "mw_hammer_replay",
    "mw_hammer_bag": "mw_hammer_bag",
    "sim_pickupcup": "sim_pickupcup",
    "shapestacks_sim": "shapestacks",
    "mw_scenes": "mw_scenes",
    "rs_scenes": "rs_scenes",
}


class UnknownDatasetError(BuiltinError):
    """A dataset/generator name no generator knows."""


def known() -> list[str]:
    return sorted(GENERATORS)


def module_for(name: str) -> Any:
    """The generator module of a built-in dataset (or generator) name."""
    mod = GENERATORS.get(name, name if name in GENERATORS.values() else None)
    if mod is None:
        raise UnknownDatasetError(f"unknown built-in dataset {name!r}; known: {', '.join(known())}")
    return importlib.import_module(f"pipeline.builtin.{mod}")


def generate(name: str, root: Path, *, progress: bool = True, force: bool = False, **options: Any) -> Path:
    """Generate (or reuse, when already complete with the same options) dataset `name` at `root`.

    Options are the generator's keyword arguments: ``seed`` and ``episodes`` (or ``images``
    for shapestacks_sim). Unknown options are an error naming the accepted ones.
    """
    mod = module_for(name)
    accepted = set(mod.DEFAULTS)
    bad = sorted(set(options) - accepted)
    if bad:
        raise BuiltinError(f"{name}: unknown option(s) {bad}; accepted: {sorted(accepted)}")
    return mod.generate(Path(root), progress=progress, force=force, **{**mod.DEFAULTS, **options})


def _coerce(value: Any) -> Any:
    """Options from `--set key=value` arrive as strings; generators take ints."""
    if isinstance(value, str) and value.lstrip("-").isdigit():
        return int(value)
    return value


def ensure_generated(
    generator: str,
    root: Path,
    *,
    options: dict[str, Any] | None = None,
    progress: bool = True,
    force: bool = False,
) -> Path:
    """Generate `generator`'s dataset at `root` unless it is already complete with these options
    (an interrupted generation resumes). Used by `soft data` and by `soft features` on a miss."""
    return generate(
        generator,
        Path(root),
        progress=progress,
        force=force,
        **{k: _coerce(v) for k, v in (options or {}).items()},
    )
