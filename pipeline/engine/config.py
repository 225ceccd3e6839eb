"""Configuration: the dataset registry, stage parameters and `--set` overrides.

The effective configuration is a plain JSON-able dict stored in the store, so
a store always says how it was made.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pipeline.core.errors import ConfigError
from pipeline.core.stage import Stage

__all__ = ["ConfigError"]  # re-exported: callers of the engine catch it from here too


REGISTRY_DIR = Path(__file__).parents[1] / "datasets"
SOURCE_KINDS = ("lerobot", "mcap", "rlbench", "hdf5", "replay_buffer", "builtin")
# Short names users type, mapped onto the parameter they mean.
ALIASES = {"backbone": "attend.backbone"}
# `--set preset=NAME`: a named set of overrides, applied where it stands (later --set items win).
PRESETS: dict[str, tuple[str, ...]] = {
    # the paper's per-frame discovery: one background for the dataset, no splitting, no tracks
    "paper": (
        "background.max_scenes=1",
        "cluster.split_gap=0",
        "track.enabled=false",
        "motion.enabled=false",
    ),
}


@dataclass(frozen=True)
class DatasetEntry:
    """One registry entry (a small TOML file): where the data is and how to read it."""

    name: str
    kind: str
    settings: dict[str, Any]  # source options: root/path, repo_id, camera_key, topics, ...
    options: dict[str, Any]  # dataset options (builtin generation: episodes, seed, ...)
    file: Path

    @property
    def description(self) -> str:
        return str(self.settings.get("description", ""))


def registry_dirs() -> list[Path]:
    """Built-in entries, plus any directories named in SOFT_DATASETS (os.pathsep-separated)."""
    extra = [Path(p) for p in os.environ.get("SOFT_DATASETS", "").split(os.pathsep) if p]
    return [REGISTRY_DIR, *extra]


def known_datasets() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for d in registry_dirs():
        if d.is_dir():
            for f in sorted(d.glob("*.toml")):
                found[f.stem] = f
    return found


def load_dataset(name: str) -> DatasetEntry:
    known = known_datasets()
    if name not in known:
        raise ConfigError(f"unknown dataset {name!r}; known datasets: {', '.join(sorted(known)) or '(none)'}")
    file = known[name]
    try:
        raw = tomllib.loads(file.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{file}: invalid TOML: {e}") from None
    kind = raw.get("kind")
    if kind not in SOURCE_KINDS:
        raise ConfigError(f"{file}: kind must be one of {', '.join(SOURCE_KINDS)}, got {kind!r}")
    options = dict(raw.pop("options", {}))
    settings = {k: _expand(v) for k, v in raw.items()}
    return DatasetEntry(name=name, kind=kind, settings=settings, options=options, file=file)


def _expand(value: Any) -> Any:
    return os.path.expandvars(value) if isinstance(value, str) else value


@dataclass(frozen=True)
class RunParams:
    """Settings of the run itself (section `run`)."""

    chunk_frames: int = 16  # frames per zarr chunk and per Dask task; changing it rebuilds the store
    workers: int = 2  # Dask workers (threads or processes)
    threads_per_worker: int = 1  # threads in each worker process of --scheduler distributed
    # What the store keeps (schemas.specs.RETENTION): all | compact | outputs. None: what the store was
    # last built with, "compact" for a new store. Dropped arrays are recomputed when a run needs them.
    retention: Literal["all", "compact", "outputs"] | None = None
    # On a Dask cluster (--scheduler tcp://...): the worker resource that every task of a stage with a
    # device setting (attend, cluster, refine, the baselines) asks one unit of, e.g. "GPU" for workers
    # started with `dask worker --resources GPU=1`; "" sends every task to any worker.
    gpu_resource: str = ""

    def __post_init__(self) -> None:
        for name in ("chunk_frames", "workers", "threads_per_worker"):
            if getattr(self, name) < 1:
                raise ConfigError(f"run.{name} must be >= 1, got {getattr(self, name)}")
        if self.gpu_resource and not self.gpu_resource.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(
                f"run.gpu_resource must be a Dask resource name like GPU, got {self.gpu_resource!r}"
            )


FOLLOW_BACKBONE = "backbone"  # a stage's `device` setting that means "wherever attend runs the backbone"


@dataclass
class Config:
    """A resolved configuration: dataset entry, one Params instance per stage, run settings."""

    dataset: DatasetEntry
    stage_params: dict[str, Any]
    run: RunParams = field(default_factory=RunParams)

    def params(self, stage: str) -> Any:
        """The stage's parameters; a `device` of "backbone" reads as attend.backbone.device, so tensor
        stages run where the backbone runs, whatever later overrides move it to (online too)."""
        try:
            p = self.stage_params[stage]
        except KeyError:
            raise ConfigError(f"no stage {stage!r}; stages: {', '.join(self.stage_params)}") from None
        if getattr(p, "device", None) == FOLLOW_BACKBONE:
            attend = self.stage_params.get("attend")
            return dataclasses.replace(p, device=getattr(getattr(attend, "backbone", None), "device", "auto"))
        return p

    def to_dict(self) -> dict[str, Any]:
        return {
            "dataset": {
                "name": self.dataset.name,
                "kind": self.dataset.kind,
                **self.dataset.settings,
                "options": self.dataset.options,
            },
            "run": dataclasses.asdict(self.run),
            "stages": {name: dataclasses.asdict(p) for name, p in self.stage_params.items()},
        }


def split_override(item: str, example: str = "cluster.k_max=6") -> tuple[str, str]:
    """The one KEY=VALUE parser of `--set` and online overrides: (stripped key, value)."""
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set expects KEY=VALUE, e.g. {example}; got {item!r}")
    return key.strip(), value


def build_config(dataset: str, stages: list[Stage], overrides: list[str] = ()) -> Config:
    """Resolve a dataset name and `--set key=value` overrides into a Config."""
    entry = load_dataset(dataset)
    params = {s.name: s.params() for s in stages}
    run = RunParams()
    for item in expand_presets(overrides):
        key, value = split_override(item)
        head, _, rest = key.partition(".")
        if head in ALIASES:
            key = ALIASES[head] + ("." + rest if rest else "")
            head, _, rest = key.partition(".")
        if head == "dataset" or (not rest and head not in params and head != "run"):
            # dataset options: `--set dataset.episodes=3` or the bare `--set episodes=3`
            opt = rest if head == "dataset" else head
            if not opt:
                raise ConfigError(f"--set {item!r}: name a dataset option, e.g. dataset.episodes=3")
            entry = _override_dataset(entry, opt, _parse_loose(value))
        elif head == "run":
            run = override(run, "run", rest, value)
        elif head in params:
            params[head] = override(params[head], head, rest, value)
        else:
            raise ConfigError(
                f"--set {item!r}: unknown section {head!r}; sections: run, dataset, {', '.join(params)}"
            )
    return Config(dataset=entry, stage_params=params, run=run)


def expand_presets(overrides: list[str] | tuple[str, ...]) -> list[str]:
    """`preset=NAME` items replaced, in place, by the preset's overrides (PRESETS)."""
    out: list[str] = []
    for item in overrides:
        key, value = split_override(item)
        if key != "preset":
            out.append(item)
        elif value in PRESETS:
            out.extend(PRESETS[value])
        else:
            raise ConfigError(f"--set {item!r}: unknown preset {value!r}; presets: {', '.join(PRESETS)}")
    return out


def _override_dataset(entry: DatasetEntry, key: str, value: Any) -> DatasetEntry:
    """File sources take `dataset.KEY` as a source setting (root, camera_key, ...); built-in datasets
    as a generation option (episodes, seed), except where the data goes (root)."""
    if entry.kind != "builtin" or key == "root":
        if key == "episodes":  # every file source reads it alike: check its form before any file
            from pipeline.sources.base import episodes_spec

            episodes_spec(value, f"--set episodes (dataset {entry.name!r})")
        settings = {**entry.settings, key: _expand(value)}
        if entry.kind == "builtin" and key == "root":
            settings = _rebase_path(entry.settings, settings)
        return dataclasses.replace(entry, settings=settings)
    value = _generator_option(entry, key, value)
    return dataclasses.replace(entry, options={**entry.options, key: value})


def _rebase_path(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """A built-in entry whose source reads `path` inside its `root` (mw_hammer_mcap, _hdf5, ...):
    moving the root with `--set dataset.root=X` moves the path with it."""
    path, root = old.get("path"), old.get("root")
    if not isinstance(path, str) or not isinstance(root, str):
        return new
    rel = os.path.relpath(path, root)
    if rel.startswith(".."):
        return new
    return {**new, "path": str(Path(new["root"]) / rel) if rel != "." else new["root"]}


def _generator_option(entry: DatasetEntry, key: str, value: Any) -> Any:
    """A built-in dataset's option checked against its generator's default: the name must be one the
    generator takes, and the value of the default's type (generators call int() on it)."""
    from pipeline.builtin import module_for

    generator = entry.settings.get("generator")
    if not generator:
        return value
    defaults = getattr(module_for(str(generator)), "DEFAULTS", {})
    where = f"--set {key}: dataset {entry.name!r} (built-in, generator {generator})"
    if key not in defaults:
        raise ConfigError(f"{where} takes no option {key!r}; options: {', '.join(sorted(defaults))}")
    kind = type(defaults[key])
    if kind is str and isinstance(value, (str, int, float)) and not isinstance(value, bool):
        return str(value)
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    raise ConfigError(f"{where}: {key} takes {_accepts(kind)}, got {value!r}")


def override(obj: Any, section: str, path: str, value: str) -> Any:
    """Return a copy of dataclass `obj` with dotted field `path` set from string `value`."""
    name, _, rest = path.partition(".")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    if name not in fields:
        raise ConfigError(
            f"unknown key {section}.{name}; valid keys of {section}: {', '.join(valid_keys(obj))}"
        )
    current = getattr(obj, name)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"{section}.{name} has no sub-keys")
        new = override(current, f"{section}.{name}", rest, value)
    else:
        if dataclasses.is_dataclass(current):
            raise ConfigError(
                f"{section}.{name} is a group; set one of: {', '.join(f'{name}.{k}' for k in valid_keys(current))}"
            )
        hint = typing.get_type_hints(type(obj)).get(name, type(current))
        new = parse_value(value, hint, f"{section}.{name}")
        if name == "device":
            _check_device(new, f"{section}.{name}")
    try:
        return dataclasses.replace(obj, **{name: new})
    except (ValueError, TypeError) as e:  # __post_init__ validation
        raise ConfigError(f"{section}.{name}={value}: {e}") from None


def _check_device(device: Any, key: str) -> None:
    """A `device` setting torch cannot read fails here, as one line, not in a worker mid-run."""
    if device in ("auto", FOLLOW_BACKBONE, "cpu") or not isinstance(device, str):
        return
    import torch

    try:
        torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise ConfigError(
            f"{key}: {device!r} is not a device; it takes auto, backbone, cpu, cuda, cuda:1, mps, ..."
        ) from None


def valid_keys(obj: Any) -> list[str]:
    keys = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            keys += [f"{f.name}.{k}" for k in valid_keys(v)]
        else:
            keys.append(f.name)
    return keys


# ---- parsing `--set` values: numbers, booleans and lists are read as TOML reads them

_NULLS = ("none", "null", "")
_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")
_PLAIN = (str, int, float, bool)  # TOML values a JSON-able config can hold (dates are not)


def parse_value(text: str, hint: Any, key: str) -> Any:
    """Parse a command-line string as the field's annotated type; a wrong type is a ConfigError whose
    one line names the key and what it accepts."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return _parse_union(text, args, key)
    if origin is typing.Literal:
        return _parse_literal(text, args, key)
    if origin in (tuple, list):
        return _parse_sequence(text, origin, args, key)
    if hint is bool:
        return _parse_bool(text, key)
    if hint in (int, float):
        return _parse_number(text, hint, key)
    if hint is str:
        return _parse_text(text, key)
    raise ConfigError(f"{key}: unsupported parameter type {_type_name(hint)}")


def _parse_union(text: str, args: tuple, key: str) -> Any:
    if type(None) in args and text.strip().lower() in _NULLS:
        return None
    for a in args:
        if a is not type(None):
            try:
                return parse_value(text, a, key)
            except ConfigError:
                pass
    accepted = [_accepts(a) for a in args if a is not type(None)] + ["none"] * (type(None) in args)
    raise ConfigError(f"{key}: {text!r} is not {' or '.join(accepted)}")


def _parse_literal(text: str, args: tuple, key: str) -> Any:
    value = _toml(text)
    for a in args:
        if str(a) == text.strip() or (type(value) is type(a) and value == a):
            return a
    raise ConfigError(f"{key}: {text!r} is not one of {', '.join(map(str, args))}")


def _parse_sequence(text: str, origin: type, args: tuple, key: str) -> Any:
    """`1,2`, `[1, 2]` or a single `1`; a fixed-length tuple must get exactly its length."""
    items = _list_items(text, key)
    variadic = len(args) == 2 and args[1] is Ellipsis
    inner = list(args[:1] * len(items)) if variadic or not args else list(args)
    if len(inner) != len(items):
        raise ConfigError(f"{key}: {text!r} has {len(items)} items; it takes {len(inner)}")
    try:
        return origin(parse_value(t, h, key) for t, h in zip(items, inner, strict=True))
    except ConfigError:
        what = " and ".join(sorted({_accepts(h) for h in inner}))
        raise ConfigError(f"{key}: {text!r} is not a list of {what}, e.g. 1,2 or [1, 2]") from None


def _list_items(text: str, key: str) -> list[str]:
    body = text.strip()
    if body.startswith("["):
        if not body.endswith("]"):
            raise ConfigError(f"{key}: {text!r} opens a list with '[' but does not close it")
        body = body[1:-1]
    if "[" in body or "]" in body:
        raise ConfigError(f"{key}: {text!r} is not a flat list; write items as 1,2 or [1, 2]")
    return [t.strip() for t in body.split(",") if t.strip()]


def _parse_bool(text: str, key: str) -> bool:
    low = text.strip().lower()
    if low in _TRUE or low in _FALSE:
        return low in _TRUE
    raise ConfigError(f"{key}: {text!r} is not {_accepts(bool)}")


def _parse_number(text: str, hint: type, key: str) -> int | float:
    value = _toml(text)
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or (hint is int and isinstance(value, float))
    ):
        raise ConfigError(f"{key}: {text!r} is not {_accepts(hint)}")
    return hint(value)


def _parse_text(text: str, key: str) -> str:
    """Any text is a string, except what TOML reads as a list or a table; "quoted" is unquoted."""
    value = _toml(text)
    if isinstance(value, (list, dict)):
        raise ConfigError(f"{key}: {text!r} is a {type(value).__name__}; it takes {_accepts(str)}")
    return value if isinstance(value, str) and text.strip()[:1] in ("'", '"') else text


def _accepts(hint: Any) -> str:
    """What a type accepts, in the words of an error message."""
    names = {bool: "a boolean (true/false)", int: "an integer (int)", float: "a number (float)", str: "text"}
    if hint in names:
        return names[hint]
    if typing.get_origin(hint) is typing.Literal:
        return "one of " + ", ".join(map(str, typing.get_args(hint)))
    return _type_name(hint)


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _toml(text: str) -> Any:
    """`text` as a TOML value (2, 1.5, true, [4, 5], "s"), or `text` itself where TOML reads no plain
    value (bare words, paths, dates, several lines)."""
    if "\n" in text or "\r" in text:
        return text
    try:
        doc = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    value = doc.get("v", text) if len(doc) == 1 else text
    return value if _is_plain(value) else text


def _is_plain(value: Any) -> bool:
    if isinstance(value, list):
        return all(_is_plain(v) for v in value)
    if isinstance(value, dict):
        return all(_is_plain(v) for v in value.values())
    return isinstance(value, _PLAIN)


def _parse_loose(text: str) -> Any:
    """Dataset options have no declared types: TOML's reading (2, 1.5, true, [4, 5]); `4,5` (numbers
    only, so comma-separated task names stay text) as a list; else the text."""
    value = _toml(text)
    if value is not text:
        return value
    if text.strip().lower() in ("true", "false"):
        return text.strip().lower() == "true"
    if "," in text:
        items = [_toml(t.strip()) for t in text.split(",")]
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
            return items
    return text


def fingerprint_params(obj: Any) -> dict[str, Any]:
    """The parameters that define a stage's result (fields marked fingerprint=False left out)."""
    out = {}
    for f in dataclasses.fields(obj):
        if not f.metadata.get("fingerprint", True):
            continue
        v = getattr(obj, f.name)
        if f.metadata.get("file") and v and Path(v).is_file():
            from pipeline.core.fingerprints import file_digests

            v = {"path": str(v), "sha256": file_digests([Path(v)])[Path(v)][:20]}
        out[f.name] = fingerprint_params(v) if dataclasses.is_dataclass(v) else v
    return out
