"""`soft log`, `soft tag`, `soft export-zarr`, `soft import-zarr`: the history of an Icechunk store,
a plain copy of it, and the conversion of a directory store into one."""

from __future__ import annotations

import argparse
import json


def _versioned(location: str):
    from pipeline.store import StoreError, is_versioned
    from pipeline.store.versioned import VersionedStore

    if not is_versioned(location):
        raise StoreError(
            f"store {location} is a zarr directory, which keeps no history; an Icechunk store is "
            "s3://bucket/prefix, gs://bucket/prefix or a path ending in .icechunk. Convert this one "
            f"with `soft import-zarr {location} {str(location).rstrip('/').removesuffix('.zarr')}.icechunk`"
        )
    return VersionedStore(location)


def _log(args: argparse.Namespace) -> int:
    """One line per snapshot of main, newest first: id, time, kind, stage, fingerprint, the writer
    (pid@host; a publish rebased onto another writer's says so), parameters."""
    from pipeline.engine.tables import aligned

    snapshots = _versioned(args.store).log()
    rows = [("snapshot", "time", "kind", "stage", "fingerprint", "writer", "parameters")]
    for s in snapshots:
        if not args.all and s.kind not in ("publish", "retention", "run", "import"):
            continue
        m = s.metadata
        params = json.dumps(m.get("params"), sort_keys=True) if m.get("params") else ""
        when = s.written_at.strftime("%Y-%m-%d %H:%M:%S")
        kind = (s.kind or s.message) + (" (rebased)" if m.get("rebased") else "")
        w = m.get("writer") or {}
        who = f"{w.get('pid')}@{w.get('host')}" if w else ""
        rows.append((s.id, when, kind, m.get("stage", ""), str(m.get("fingerprint", ""))[:16], who, params))
    print("\n".join(aligned(rows)))
    return 0


def _tag(args: argparse.Namespace) -> int:
    from pipeline.store.versioned import tag_snapshot

    _versioned(args.store)
    sid = tag_snapshot(args.store, args.name, args.snapshot)
    print(f"tagged {sid} as {args.name}")
    return 0


def _export(args: argparse.Namespace) -> int:
    from pipeline.store.versioned import export_zarr

    _versioned(args.store)
    out, sid = export_zarr(
        args.store, args.out, snapshot=args.snapshot, tag=args.tag, overwrite=args.overwrite
    )
    print(f"wrote {out} (snapshot {sid})")
    return 0


def _import(args: argparse.Namespace) -> int:
    from pipeline.store import StoreError, is_versioned
    from pipeline.store.versioned import import_zarr

    if is_versioned(args.source):
        raise StoreError(f"{args.source} is an Icechunk store already; import-zarr reads a zarr directory")
    if not is_versioned(args.store):
        raise StoreError(
            f"{args.store}: the new store must be s3://bucket/prefix, gs://bucket/prefix or a path "
            "ending in .icechunk"
        )
    sid = import_zarr(args.source, args.store)
    print(f"imported {args.source} into {args.store} (snapshot {sid}); {args.source} is unchanged")
    return 0


def _gc(args: argparse.Namespace) -> int:
    import datetime

    from pipeline.store import StoreError
    from pipeline.store.versioned import reclaim

    _versioned(args.store)
    if args.keep_days < 0:
        raise StoreError(f"soft gc: --keep-days must be >= 0, got {args.keep_days}")
    r = reclaim(args.store, datetime.timedelta(days=args.keep_days))
    print(
        f"{args.store}: expired {r.expired} snapshots older than {args.keep_days:g} days; "
        f"deleted {r.chunks} chunks ({r.bytes / 1e6:.1f} MB)"
    )
    return 0


def add_parser(subparsers) -> None:
    lg = subparsers.add_parser(
        "log", help="list an Icechunk store's snapshots: stage, fingerprint, time, parameters"
    )
    lg.add_argument(
        "store", help="an Icechunk store: s3://bucket/prefix, gs://bucket/prefix or PATH.icechunk"
    )
    lg.add_argument(
        "--all", action="store_true", help="also the build branches' batch commits reached from main"
    )
    lg.set_defaults(func=_log)
    t = subparsers.add_parser("tag", help="name a snapshot of an Icechunk store (default: main's tip)")
    t.add_argument("store")
    t.add_argument("name")
    t.add_argument("--snapshot", help="the snapshot id to tag (default: main's tip)")
    t.set_defaults(func=_tag)
    e = subparsers.add_parser(
        "export-zarr", help="write one snapshot of an Icechunk store as a plain zarr v3 directory"
    )
    e.add_argument("store")
    e.add_argument("out", help="the zarr directory to write")
    pin = e.add_mutually_exclusive_group()
    pin.add_argument("--snapshot", help="a snapshot id (default: main's tip)")
    pin.add_argument("--tag", help="a tag")
    e.add_argument("--overwrite", action="store_true", help="replace an existing directory at OUT")
    e.set_defaults(func=_export)
    i = subparsers.add_parser(
        "import-zarr", help="convert a directory store into a new Icechunk store, as one commit"
    )
    i.add_argument("source", help="a store in the directory layout (data/stores/NAME.zarr)")
    i.add_argument(
        "store", help="the new Icechunk store: s3://bucket/prefix, gs://bucket/prefix or PATH.icechunk"
    )
    i.set_defaults(func=_import)
    g = subparsers.add_parser(
        "gc", help="expire an Icechunk store's old snapshots and delete the chunks only they held"
    )
    g.add_argument("store")
    g.add_argument(
        "--keep-days",
        type=float,
        default=7.0,
        help="keep snapshots younger than this (default 7); main's tip, tags and unfinished builds stay",
    )
    g.set_defaults(func=_gc)
