"""Demonstration sources and the factory that builds one from a registry entry.

`make_source(kind, options, on_error)` takes the source settings of a dataset
TOML (root, repo_id, camera_key, ... for lerobot; path, image_topic, ... for
mcap). `missing_data_message(name, entry)` is what the config loader prints
when a user-supplied dataset (rlb_*) is not on this machine.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from pipeline.sources.base import EpisodeInfo, Source, SourceError, SourceIndex

__all__ = [
    "EpisodeInfo",
    "Source",
    "SourceError",
    "SourceIndex",
    "data_available",
    "make_source",
    "missing_data_message",
]

# Keys a registry entry may carry per kind; everything else is an error (typos must not pass silently).
_DOC_KEYS = {"kind", "description", "task"}
SOURCE_KEYS: dict[str, tuple[str, ...]] = {
    "lerobot": ("root", "repo_id", "camera_key", "action_key", "state_key", "episodes", "revision"),
    "mcap": (
        "path",
        "image_topic",
        "action_topic",
        "state_topic",
        "tolerance_s",
        "action_field",
        "state_field",
        "action_align",
        "state_align",
        "time_base",
        "action_from_state",
    ),
    "rlbench": ("root", "camera", "action", "fps", "mask_background_fraction"),
    "hdf5": (
        "path",
        "camera_key",
        "action_key",
        "state_key",
        "mask_key",
        "filter_key",
        "episodes",
        "fps",
        "flip_vertical",
    ),
    "replay_buffer": ("path", "camera_key", "action_key", "state_key", "episodes", "fps"),
}
# Kinds that read one path (a file or a folder) rather than a dataset root.
PATH_KINDS = ("mcap", "hdf5", "replay_buffer")
LEROBOT_ONLY = ("repo_id", "camera_key", "action_key", "state_key", "episodes", "revision")
_UNSET_VAR = re.compile(r"\$\{?([A-Za-z_][A-Za-z0-9_]*)\}?")


def _clean(kind: str, options: dict[str, Any]) -> dict[str, Any]:
    if kind not in SOURCE_KEYS:
        raise SourceError(f"unknown source kind {kind!r}; file sources: {', '.join(SOURCE_KEYS)}")
    allowed = SOURCE_KEYS[kind]
    if (
        kind in PATH_KINDS and "root" in options
    ):  # built-in entries name where they generate; path is what is read
        options = dict(options)
        root = options.pop("root")
        options.setdefault("path", root)
    unknown = sorted(k for k in options if k not in allowed and k not in _DOC_KEYS)
    if unknown:
        raise SourceError(f"{kind} source: unknown option(s) {unknown}; valid options: {', '.join(allowed)}")
    opts = {k: v for k, v in options.items() if k in allowed and v not in (None, "")}
    for key in ("root", "path"):
        value = opts.get(key)
        if isinstance(value, str):
            m = _UNSET_VAR.search(value)
            if m:
                raise SourceError(
                    f"{kind} source: {key} = {value!r} names the environment variable {m.group(1)}, "
                    "which is not set; set it to the dataset's location or override the entry's "
                    f"{key} (e.g. --set dataset.{key}=/path)"
                )
    return opts


def _rlbench_root(kind: str, options: dict[str, Any]) -> bool:
    """A 'lerobot' entry whose root is an RLBench task folder is read as kind 'rlbench'."""
    root = options.get("root")
    if kind != "lerobot" or not isinstance(root, str) or "$" in root:
        return False
    from pipeline.sources.rlbench import is_rlbench_task

    return is_rlbench_task(Path(root))


def make_source(kind: str, options: dict[str, Any], on_error: str = "raise") -> Source:
    """A Source for a registry entry's settings (kind 'lerobot', 'mcap', 'rlbench', 'hdf5' or
    'replay_buffer').

    A 'lerobot' entry whose root holds RLBench's own layout instead of a LeRobot dataset is read
    as 'rlbench' (the LeRobot keys are then ignored), so `rlb_*` entries take either.
    """
    if _rlbench_root(kind, options):
        kind, options = "rlbench", {k: v for k, v in options.items() if k not in LEROBOT_ONLY}
    opts = _clean(kind, dict(options))
    if kind == "rlbench":
        from pipeline.sources.rlbench import RLBenchSource

        if "root" not in opts:
            raise SourceError("rlbench source: the entry needs root = '<RLBench task folder>'")
        return RLBenchSource(on_error=on_error, **opts)
    if kind == "lerobot":
        from pipeline.sources.lerobot import LeRobotSource

        return LeRobotSource(on_error=on_error, **opts)
    if "path" not in opts:
        raise SourceError(f"{kind} source: the entry needs path = '<{_PATH_WHAT[kind]}>'")
    if kind == "hdf5":
        from pipeline.sources.hdf5 import Hdf5Source

        return Hdf5Source(on_error=on_error, **opts)
    if kind == "replay_buffer":
        from pipeline.sources.replay_buffer import ReplayBufferSource

        return ReplayBufferSource(on_error=on_error, **opts)
    from pipeline.sources.mcap import McapSource

    return McapSource(on_error=on_error, **opts)


_PATH_WHAT = {
    "mcap": "file.mcap, file.bag or directory",
    "hdf5": "robomimic .hdf5 file or a directory of them",
    "replay_buffer": "replay buffer .zarr directory or .zarr.zip",
}


def data_available(kind: str, options: dict[str, Any]) -> bool:
    """Whether the data an entry names is on this machine (or a hub repo id is reachable). No download."""
    try:
        opts = _clean(kind, dict(options))
    except SourceError:
        return False
    if kind in PATH_KINDS:
        return Path(str(opts.get("path", ""))).expanduser().exists()
    root = opts.get("root")
    if root and (kind == "rlbench" or _rlbench_root(kind, opts)):
        from pipeline.sources.rlbench import is_rlbench_task

        return is_rlbench_task(Path(str(root)))
    if root and (Path(str(root)).expanduser() / "meta" / "info.json").is_file():
        return True
    if opts.get("repo_id"):
        from pipeline.sources.lerobot import hub_reachable

        if not root:
            try:
                from lerobot.utils.constants import HF_LEROBOT_HOME

                if (Path(HF_LEROBOT_HOME) / opts["repo_id"] / "meta" / "info.json").is_file():
                    return True
            except Exception:
                pass
        return hub_reachable()
    return False


def missing_data_message(name: str, entry: Any) -> str:
    """What to tell a user whose dataset `name` is not here: where to put it, how to make it, what runs offline.

    `entry` is a pipeline.engine.config.DatasetEntry or the raw settings dict.
    """
    settings = dict(getattr(entry, "settings", entry) or {})
    kind = getattr(entry, "kind", settings.get("kind", "lerobot"))
    file = getattr(entry, "file", None)
    where = f" (registry entry {file})" if file else ""
    lines = [f"dataset {name!r} is not on this machine{where}."]
    if kind in PATH_KINDS:
        path = str(settings.get("path", ""))
        lines.append(f"  It reads path = {path!r}; put the {_PATH_WHAT[kind]} there.")
    else:
        root = str(settings.get("root", ""))
        m = _UNSET_VAR.search(root)
        if m:
            lines.append(
                f"  Put a LeRobot v3.0 (or v2.1) dataset somewhere and point {m.group(1)} at it:\n"
                f"      export {m.group(1)}=/data/{name}        # the directory holding meta/info.json\n"
                f'  or override the root for one run: make features DATASET={name} ARGS="--set dataset.root=/data/{name}"'
            )
        elif root:
            lines.append(
                f"  Expected at {root} a LeRobot dataset (a directory holding meta/info.json) or an RLBench "
                "task folder (variation<N>/episodes/episode<M>/, as RLBench's tools/dataset_generator.py "
                "writes it)."
            )
        repo = settings.get("repo_id")
        if repo:
            lines.append(
                f"  With a network, the hub copy {repo!r} is used (or download it yourself: "
                f"`hf download {repo} --repo-type dataset --local-dir /data/{name}`)."
            )
    lines.append(
        "  RLBench demos need no conversion: record them with RLBench's tools/dataset_generator.py and point\n"
        f'  the root at the task folder: make features DATASET={name} ARGS="--set dataset.root=/data/rlbench/<task>"\n'
        "  (front camera, state = joint positions + gripper_open, action = the next step's; docs/sources.md)."
    )
    lines.append(
        "  Offline, the built-in dataset runs without any download: make features DATASET=sim_pickupcup"
    )
    return "\n".join(lines)
