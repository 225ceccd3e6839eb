"""What a store holds and what it costs: bytes on disk per group and array, per frame, and which
stage groups were built by the code version this checkout has (`soft info STORE`).

Sizes are the files on disk (zarr chunks after compression), so they are what a user pays in
storage; the uncompressed size is beside them to show what each codec saves. On an Icechunk store
(s3://, gs://, PATH.icechunk) they are the bytes of the chunks and metadata the snapshot read holds,
as Icechunk's manifests record them: chunks only older snapshots hold are not counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pipeline.engine.tables import aligned
from pipeline.store import ArrayLayout, Store, open_store, store_location


@dataclass
class GroupInfo:
    name: str
    stage: str | None
    built_version: str | None
    code_version: str | None
    disk_bytes: int = 0  # everything under the group's folder, metadata included
    arrays: list[ArrayLayout] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)  # by retention; recomputed when a run needs them
    current: bool | None = None  # the last run's verdict (root attrs), None when unrecorded
    run_status: str | None = None  # the last run's plan status of the stage (fresh, disabled, ...)

    @property
    def status(self) -> str:
        if self.stage is None:
            return "-"
        if self.built_version is None:
            return "not published"
        if self.code_version is not None and self.built_version != self.code_version:
            return f"stale (built by v{self.built_version}, code v{self.code_version})"
        if self.run_status == "disabled":
            return "disabled in the last run (left from an earlier one)"
        if self.current is False:
            return "not current (the last run did not finish it)"
        return "current"


def store_info(path: Path | str | Store) -> tuple[int, list[GroupInfo]]:
    """(frames, groups) of a published store: a location (a directory, PATH.icechunk, s3://...,
    gs://...) or a store opened already (`open_store`, pinned to a snapshot or tag)."""
    from pipeline.engine.registry import all_stages
    from schemas.specs import SPECS

    store = path if isinstance(path, Store) else open_store(store_location(path))
    if not store.exists():
        what = "no Icechunk repository with a published store" if store.versioned else "no zarr.json"
        raise FileNotFoundError(f"{store.path}: no store here ({what})")
    versions = {s.name: s.version for s in all_stages()}
    layout = store.layout()
    attrs = store.attrs()
    n_frames = int(attrs.get("n_frames") or 0)
    runs = attrs.get("stages") or {}
    current = store.current_stages()
    groups = []
    for gname, arrays in layout.items():
        stage = next((s.stage for s in SPECS.values() if s.group == gname), None)
        manifest = store.manifest(gname) or {}
        info = GroupInfo(
            gname, stage, manifest.get("version"), versions.get(stage or ""), store.node_bytes(gname)
        )
        info.dropped = store.missing_arrays(gname, manifest)
        run_state = runs.get(stage or "")
        if isinstance(run_state, dict) and current is not None:
            info.current = stage in current
            info.run_status = run_state.get("status")
        info.arrays.extend(arrays)
        if store.has_node(f"{gname}/fit"):
            fit = store.node_bytes(f"{gname}/fit")
            info.arrays.append(ArrayLayout(f"{gname}/fit/*", (), "", (), "", fit, 0))
        groups.append(info)
    return n_frames, groups


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TB"


def format_info(
    path: Path | str,
    n_frames: int,
    groups: list[GroupInfo],
    arrays: bool = False,
    retention: str | None = None,
    snapshot: str | None = None,
) -> str:
    """`snapshot`: the Icechunk snapshot the sizes are of, named in the first line."""
    total = sum(g.disk_bytes for g in groups)
    per = max(n_frames, 1)
    where = f"{path} (snapshot {snapshot})" if snapshot else f"{path}"
    lines = [f"{where}: {n_frames} frames, {_size(total)} on disk ({_size(total / per)} per frame)"]
    dropped = [a for g in groups for a in g.dropped]
    if dropped:
        lines.append(
            f"  retention {retention or '?'}: dropped {', '.join(dropped)} "
            "(recomputed when a run needs them; --set run.retention=all keeps them)"
        )
    rows = [("group", "stage status", "on disk", "per frame", "share")]
    for g in sorted(groups, key=lambda g: -g.disk_bytes):
        rows.append(
            (
                g.name,
                g.status,
                _size(g.disk_bytes),
                _size(g.disk_bytes / per),
                f"{100 * g.disk_bytes / max(total, 1):.1f}%",
            )
        )
    lines += ["  " + r for r in aligned(rows)]
    if arrays:
        rows = [("array", "shape", "dtype", "chunks", "codec", "on disk", "uncompressed", "ratio")]
        for g in groups:
            for a in sorted(g.arrays, key=lambda a: -a.disk_bytes):
                ratio = f"{a.raw_bytes / a.disk_bytes:.1f}x" if a.disk_bytes and a.raw_bytes else "-"
                rows.append(
                    (
                        a.name,
                        str(a.shape),
                        a.dtype,
                        str(a.chunks),
                        a.codec,
                        _size(a.disk_bytes),
                        _size(a.raw_bytes),
                        ratio,
                    )
                )
        lines += [""] + ["  " + r for r in aligned(rows)]
    return "\n".join(lines)
