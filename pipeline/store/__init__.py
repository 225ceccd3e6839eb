"""The feature store on disk: a zarr v3 directory plus a sidecar work folder.

    <name>.zarr/          published arrays, one group per store group (frames/, attend/, ...)
    <name>.zarr.soft/     lock, building/<stage>-<fingerprint>/ (a zarr hierarchy being
                          written, with chunks/<i> completion markers), trash/

A stage being (re)computed writes into its building folder; only when every
chunk is done does the runner swap it in for the published groups. So an
interrupted or failed run never destroys what an earlier run produced, and a
re-run resumes from the markers.

A `--store` of `s3://bucket/prefix`, `gs://bucket/prefix` or a local path ending in `.icechunk` is
an Icechunk repository instead (pipeline/store/versioned.py): commits and snapshots in place of
building folders, markers and renames. `open_store` / `open_writer` pick the engine.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from pipeline.core.errors import ConfigError
from pipeline.store.lock import StoreLock
from pipeline.store.pins import Pins, pin_groups
from schemas import SCHEMA_VERSION, SPECS, SchemaError, validate_arrays
from schemas.specs import RETENTION

MANIFEST_ATTR = "soft_manifest"
DEFAULT_STORE_DIR = Path("data/stores")
VERSIONED_SCHEMES = ("s3://", "gs://")
VERSIONED_SUFFIX = ".icechunk"

# A zarr hierarchy the store functions write into: a directory, or an Icechunk session (a fork a
# worker writes through, or the coordinator's writable session).
Root = Path | str | Any


class StoreError(ConfigError):
    """A store cannot be opened or written as asked; the message names the store."""


def is_versioned(location: Path | str) -> bool:
    """Icechunk when `--store` is s3://bucket/prefix, gs://bucket/prefix or a path ending in .icechunk;
    today's directory layout otherwise."""
    text = str(location)
    return text.startswith(VERSIONED_SCHEMES) or text.rstrip("/").endswith(VERSIONED_SUFFIX)


def store_location(text: Path | str) -> Path | str:
    """A `--store` value as the store functions take it: URLs stay strings, paths become Paths."""
    return str(text) if "://" in str(text) else Path(text)


def open_store(location: Path | str, *, snapshot: str | None = None, tag: str | None = None) -> Store:
    """A read-only view of the store at `location`, in its engine; `snapshot`/`tag` pin an Icechunk one."""
    if is_versioned(location):
        from pipeline.store.versioned import VersionedStore

        return VersionedStore(location, snapshot=snapshot, tag=tag)
    if snapshot or tag:
        raise StoreError(
            f"store {location}: snapshots and tags need an Icechunk store "
            f"(a path ending in {VERSIONED_SUFFIX}, s3:// or gs://)"
        )
    return Store(location)


def open_writer(location: Path | str) -> StoreWriter:
    """The runner's writer of the store at `location`, in its engine."""
    if is_versioned(location):
        from pipeline.store.versioned import VersionedWriter

        return VersionedWriter(location)  # type: ignore[return-value]
    return StoreWriter(location)


def location_name(location: Path | str) -> str:
    """The last part of a store location, for titles and output names: `data/stores/mw_hammer.zarr`
    -> `mw_hammer.zarr`, `s3://bucket/stores/mw_hammer` -> `mw_hammer`."""
    text = str(location).rstrip("/")
    return text.rsplit("/", 1)[-1] if "://" in text else Path(text).name


def beside_store(location: Path | str, name: str) -> Path:
    """A local path called `name` beside a store on local disk, or in the current directory for a
    store on object storage (s3://, gs://), where nothing local sits beside it."""
    text = str(location)
    return Path(name) if "://" in text else Path(text).with_name(name)


def default_store(dataset: str) -> Path:
    """Where `soft features --dataset NAME` writes without --store."""
    return DEFAULT_STORE_DIR / f"{dataset}.zarr"


def compressors_for(dtype: str):
    if dtype == "str":
        return "auto"
    return BloscCodec(
        cname="zstd", clevel=3, shuffle="shuffle" if np.dtype(dtype).itemsize > 1 else "bitshuffle"
    )


TRIAL_MIN_BYTES = 1 << 16  # smaller first chunks are too small to tell the codecs apart


def compressors_for_data(dtype: str, sample: np.ndarray | None):
    """Blosc zstd-3 with (bit)shuffle, or plain zstd-3 over the whole chunk, whichever packs the
    first chunk smaller.

    Blosc compresses in blocks of a few hundred KB, so it cannot see that frame t+1 repeats frame t;
    zstd over a 16-frame chunk can. On simulator renders (static background) that is 10x smaller
    frames (64 -> 7 KB/frame on sim_pickupcup); with camera noise bit-shuffled Blosc wins (95 vs
    115 KB/frame). Both are lossless and decode faster than a frame is read, so the data decides.
    """
    default = compressors_for(dtype)
    if dtype == "str" or sample is None or sample.nbytes < TRIAL_MIN_BYTES:
        return default
    import numcodecs

    sample = np.ascontiguousarray(sample)
    shuffle = numcodecs.Blosc.SHUFFLE if sample.dtype.itemsize > 1 else numcodecs.Blosc.BITSHUFFLE
    blosc = len(numcodecs.Blosc(cname="zstd", clevel=3, shuffle=shuffle).encode(sample))
    zstd = len(numcodecs.Zstd(level=3).encode(sample))
    return ZstdCodec(level=3) if zstd < blosc else default


def open_root(root: Root, mode: str = "r") -> zarr.Group:
    """The zarr group at a directory, or of an Icechunk session (read and written alike)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if isinstance(root, str | Path):
            return zarr.open_group(str(root), mode=mode, zarr_format=3)
        return zarr.open_group(root.store, mode=mode, zarr_format=3)


def create_frame_array(
    root: Root,
    name: str,
    n_frames: int,
    row_shape: tuple[int, ...],
    chunk_frames: int,
    sample: np.ndarray | None = None,
):
    """Create (or reopen, when it already has this shape) a frame-chunked array under `root`;
    `sample` (the first chunk) picks the codec, see `compressors_for_data`."""
    s = SPECS[name]
    shape = (n_frames, *row_shape)
    chunks = (chunk_frames, *(max(1, d) for d in row_shape))
    g = open_root(root, "a")
    if name in g:
        a = g[name]
        if a.shape == shape and str(a.dtype) == s.dtype:
            return a
    return g.create_array(
        name,
        shape=shape,
        chunks=chunks,
        dtype=s.dtype,
        compressors=compressors_for_data(s.dtype, sample),
        dimension_names=s.dims,
        overwrite=True,
    )


def write_small_array(root: Root, name: str, values: np.ndarray) -> None:
    """Whole (unchunked) arrays: episode tables and fit state."""
    g = open_root(root, "a")
    dtype = "str" if values.dtype.kind in "UO" else values.dtype
    a = g.create_array(
        name,
        shape=values.shape,
        dtype=dtype,
        compressors=compressors_for("str" if dtype == "str" else str(values.dtype)),
        overwrite=True,
    )
    if values.size:
        a[...] = values


@dataclass(frozen=True)
class ArrayLayout:
    """One published array as stored: shape, dtype, chunks, codecs, bytes on disk and uncompressed."""

    name: str  # "group/array"
    shape: tuple[int, ...]
    dtype: str
    chunks: tuple[int, ...]
    codec: str
    disk_bytes: int
    raw_bytes: int


def codec_description(arr: zarr.Array) -> str:
    comps = getattr(arr, "compressors", ()) or ()
    return (
        ", ".join(
            type(c).__name__
            + (f"({c.cname}, {c.clevel}, {c.shuffle})" if hasattr(c, "cname") else "")
            + (f"({c.level})" if hasattr(c, "level") else "")
            for c in comps
        )
        or "-"
    )


class Store:
    """Read-only view of one store: published state, manifests, building folders, arrays.

    Writing is `StoreWriter`'s; the chunk writers below serve the runner's tasks."""

    versioned = False  # an Icechunk store (pipeline/store/versioned.py) says True

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.work = self.path.with_name(self.path.name + ".soft")

    def lock(self) -> StoreLock | contextlib.nullcontext:
        """What keeps out a second writer: a lock file in the work folder (none on object storage,
        where a publish is a conditional update of main)."""
        if self.work is None:
            return contextlib.nullcontext()
        return StoreLock(self.work / "lock", f"store {self.path}")

    def pin(self) -> Pins:
        """What a reader checks after each read to know that no group changed under it: every
        group's version now (pipeline/store/pins.py). Refused while a writer holds the lock."""
        return pin_groups(self.path, self.work)

    # ---- published state -------------------------------------------------
    def root_group(self) -> zarr.Group:
        return open_root(self.path)

    def exists(self) -> bool:
        return (self.path / "zarr.json").exists()

    def has_node(self, name: str) -> bool:
        """Whether a published group or array `name` ("bind", "attend/feats") is there."""
        return (self.path / name).is_dir()

    def attrs(self) -> dict[str, Any]:
        return dict(self.root_group().attrs) if self.exists() else {}

    def check_schema(self) -> None:
        """Refuse stores written under another schema version; validate array shapes, except in
        stale groups (`stale_groups`): a run that rebuilt an upstream stage at another size and then
        stopped leaves them, and the next run rebuilds them rather than refusing the store."""
        if not self.exists():
            return
        version = self.attrs().get("schema_version")
        if version != SCHEMA_VERSION:
            raise SchemaError(
                f"store {self.path} has schema version {version}, this code writes {SCHEMA_VERSION}; "
                f"rebuild it: delete {self.path} (and {self.work}) and run `soft features` again, "
                f"or pass --store to write a new one"
            )
        stale = self.stale_groups()
        arrays = {n: a for n, a in self.published_arrays().items() if n.split("/", 1)[0] not in stale}
        validate_arrays(arrays, str(self.path))

    def stale_groups(self) -> set[str]:
        """Published groups built on what is no longer published: their manifest's upstream
        fingerprints differ from the upstream stages' groups now, directly or through another stale
        group. (The planner rebuilds them; readers refuse them as not current.)"""
        manifests = {name: m for name, _ in self.root_group().groups() if (m := self.manifest(name))}
        published: dict[str, set[str]] = {}
        for m in manifests.values():
            published.setdefault(m.get("stage"), set()).add(m.get("fingerprint"))
        stale: set[str] = set()
        grew = True
        while grew:
            grew = False
            for m in manifests.values():
                upstream = (m.get("upstream") or {}).items()
                if m.get("stage") not in stale and any(
                    u in stale or published.get(u) != {fp} for u, fp in upstream
                ):
                    stale.add(m.get("stage"))
                    grew = True
        return {name for name, m in manifests.items() if m.get("stage") in stale}

    def published_arrays(self) -> dict[str, tuple[tuple[int, ...], str]]:
        out = {}
        root = self.root_group()
        for group_name, group in root.groups():
            for arr_name, arr in group.arrays():
                out[f"{group_name}/{arr_name}"] = (arr.shape, str(arr.dtype))
        return out

    def node_bytes(self, name: str) -> int:
        """Bytes stored under a published group or array ("bind", "bind/fit", "frames/image"),
        its metadata included: the files under its folder (0 when absent)."""
        return disk_bytes(self.path / name)

    def layout(self) -> dict[str, list[ArrayLayout]]:
        """group -> how each of its published arrays is stored (for `soft info`)."""
        root = self.root_group()
        return {
            group_name: [
                ArrayLayout(
                    f"{group_name}/{arr_name}",
                    tuple(arr.shape),
                    str(arr.dtype),
                    tuple(arr.chunks),
                    codec_description(arr),
                    self.node_bytes(f"{group_name}/{arr_name}"),
                    int(np.prod(arr.shape)) * (arr.dtype.itemsize if hasattr(arr.dtype, "itemsize") else 0),
                )
                for arr_name, arr in sorted(group.arrays())
            ]
            for group_name, group in sorted(root.groups())
        }

    def read_arrays(self, names: Iterable[str]) -> dict[str, np.ndarray]:
        """Whole published arrays by name ("group/array", "stage/fit/key"); KeyError when absent."""
        root = self.root_group() if self.exists() else None
        out = {}
        for name in names:
            if root is None or name not in root:
                raise KeyError(f"{self.path}: no published array {name}")
            out[name] = np.asarray(root[name][...])
        return out

    def manifest(self, group: str) -> dict[str, Any] | None:
        if not (self.path / group / "zarr.json").exists():
            return None
        return (
            json.loads(json.dumps(dict(open_root(self.path / group).attrs).get(MANIFEST_ATTR) or {})) or None
        )

    # ---- building ----------------------------------------------------------
    def building(self, stage: str, fingerprint: str) -> Path:
        return self.work / "building" / f"{stage}-{fingerprint[:16]}"

    def unfinished_builds(self) -> dict[tuple[str, str], tuple[frozenset[int], bool]]:
        """(stage, fingerprint prefix) -> (completed chunks, fit done) of every building folder that
        still holds a group. A folder with markers only was left by a publish that moved every group
        and stopped before removing it: nothing there to resume."""
        out = {}
        base = self.work / "building"
        for d in sorted(base.iterdir()) if base.is_dir() else ():
            stage, _, prefix = d.name.rpartition("-")
            marks = d / "chunks"
            holds_groups = any((g / "zarr.json").exists() for g in d.iterdir() if g.name != "chunks")
            if stage and marks.is_dir() and holds_groups:
                chunks = frozenset(int(m.name) for m in marks.iterdir() if m.name.isdigit())
                out[(stage, prefix)] = (chunks, (marks / "fit").exists())
        return out

    def current_stages(self) -> set[str] | None:
        """Stages the last run left current, each with every published group at its fingerprint;
        None when the store has no record of a run."""
        runs = self.attrs().get("stages")
        if runs is None:
            return None
        groups: dict[str, set[str]] = {}
        for s in SPECS.values():
            groups.setdefault(s.stage, set()).add(s.group)
        current = set()
        for name, st in runs.items():
            if not (isinstance(st, dict) and st.get("current") and st.get("fingerprint")):
                continue
            fps = {m.get("fingerprint") for g in groups.get(name, ()) if (m := self.manifest(g))}
            if fps == {st["fingerprint"]}:
                current.add(name)
        return current

    def completed_chunks(self, stage: str, fingerprint: str) -> set[int]:
        d = self.building(stage, fingerprint) / "chunks"
        return {int(p.name) for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()

    def fit_done(self, stage: str, fingerprint: str) -> bool:
        return (self.building(stage, fingerprint) / "chunks" / "fit").exists()

    def dropped_note(self, name: str) -> str:
        """Why a published array is absent, when retention dropped it ("" otherwise)."""
        manifest = self.manifest(name.split("/", 1)[0]) or {}
        if name not in manifest.get("dropped", ()):
            return ""
        keep = "all" if name in RETENTION["compact"] else "compact"
        return (
            f"{name} was dropped under run.retention={manifest.get('retention')}; "
            f"`soft features --set run.retention={keep}` recomputes it and keeps it"
        )

    def missing_arrays(self, group: str, manifest: dict[str, Any] | None = None) -> list[str]:
        """Arrays the group's stage published that are not on disk now (dropped by retention);
        `manifest`: the group's, when the caller has read it already."""
        manifest = (manifest if manifest is not None else self.manifest(group)) or {}
        return [n for n in manifest.get("arrays", []) if n.split("/", 1)[0] == group and not self.has_node(n)]


class StoreWriter(Store):
    """The one writer of a store (the runner, under the store lock): root attributes, building
    folders, publishing and retention. Everything else reads through `Store` or the loader."""

    def set_root_attrs(self, **attrs: Any) -> None:
        root = open_root(self.path, "a")
        root.update_attributes(json.loads(json.dumps(attrs, default=str)))

    def discard_building(self, stage: str, keep: str | None = None) -> None:
        """Remove a stage's unfinished builds (all but fingerprint `keep`)."""
        base = self.work / "building"
        if not base.is_dir():
            return
        for d in base.glob(f"{stage}-*"):
            if keep is None or d.name != f"{stage}-{keep[:16]}":
                shutil.rmtree(d, ignore_errors=True)

    def publish(self, stage: str, fingerprint: str, groups: Iterable[str], manifest: dict[str, Any]) -> None:
        """Swap a finished build in for the stage's published groups.

        Every group gets the stage's manifest (with the full list of arrays it wrote) before the first
        one moves. A publish cut short (a kill between two groups' renames) leaves the rest in the
        building folder with that manifest; the planner sees the groups' fingerprints disagree and
        the next run finishes the publish (pipeline/engine/planner.py, "publish interrupted").
        """
        src = self.building(stage, fingerprint)
        trash = self.work / "trash" / f"{stage}-{time.time_ns()}"
        trash.mkdir(parents=True, exist_ok=True)
        if not self.exists():
            open_root(self.path, "a")
        built = [g for g in groups if (src / g).exists()]
        fp = manifest.get("fingerprint")
        started = [m for g in built if (m := dict(open_root(src / g).attrs).get(MANIFEST_ATTR) or {})]
        prior = next((m for m in started if m.get("fingerprint") == fp and "arrays" in m), None)
        if prior is not None:
            manifest = prior  # finishing an interrupted publish: keep the manifest it started with
        else:
            # what the stage wrote: retention may drop some later, and the planner tells dropped from never-made
            manifest = {
                **json.loads(json.dumps(manifest, default=str)),
                "arrays": sorted(f"{g}/{a}" for g in built for a, _ in open_root(src / g).arrays()),
            }
        for g in built:  # every group carries the manifest before the first one moves
            open_root(src / g, "a").attrs[MANIFEST_ATTR] = manifest
        # a group of this stage the new build did not write (ground truth from a source without it) is
        # the old build's: it goes first, unless an interrupted publish of this build already put it there
        for g in groups:
            leftover = g not in built and (self.path / g).exists()
            if leftover and (self.manifest(g) or {}).get("fingerprint") != fp:
                os.replace(self.path / g, trash / g)
        for g in built:
            if (self.path / g).exists():
                os.replace(self.path / g, trash / g)
            os.replace(src / g, self.path / g)
        shutil.rmtree(src, ignore_errors=True)
        shutil.rmtree(trash, ignore_errors=True)

    def drop_arrays(self, names: Iterable[str], retention: str) -> dict[str, int]:
        """Remove published arrays (retention); their group's manifest records it. Returns the bytes
        each freed.

        The manifest is written first: a kill in between leaves an array that is still there but listed
        as dropped, which is harmless, since the planner goes by what is on disk.
        """
        by_group: dict[str, list[str]] = {}
        for n in names:
            by_group.setdefault(n.split("/", 1)[0], []).append(n)
        freed = {}
        trash = self.work / "trash" / f"retention-{time.time_ns()}"
        for g, arrays in by_group.items():
            attrs = open_root(self.path / g, "a").attrs
            manifest = dict(attrs.get(MANIFEST_ATTR) or {})
            manifest["dropped"] = sorted(set(manifest.get("dropped", [])) | set(arrays))
            manifest["retention"] = retention
            attrs[MANIFEST_ATTR] = manifest
            for n in arrays:
                src = self.path / n
                if src.exists():
                    freed[n] = disk_bytes(src)
                    (trash / g).mkdir(parents=True, exist_ok=True)
                    os.replace(src, trash / n)
        shutil.rmtree(trash, ignore_errors=True)
        return freed


def disk_bytes(path: Path) -> int:
    """Bytes of every file under `path` (what a group or array costs on disk)."""
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def mark_chunk_done(building: Path, chunk: int | str) -> None:
    d = building / "chunks"
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{chunk}.tmp{os.getpid()}"
    tmp.write_text(str(time.time()))
    os.replace(tmp, d / str(chunk))
