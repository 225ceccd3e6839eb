"""`soft inspect PATH`: topics, types, counts and rates of an MCAP file or bag; features of a LeRobot root.
`soft info STORE`: what a feature store (a directory or Icechunk) holds and costs, per group and array."""

from __future__ import annotations

import argparse
import json
import sys


def _inspect(args: argparse.Namespace) -> int:
    from pipeline.sources.inspect import format_report, inspect_path

    report = inspect_path(args.path)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def _info(args: argparse.Namespace) -> int:
    from pipeline.consumers.store_info import format_info, store_info
    from pipeline.store import open_store, store_location

    store = open_store(store_location(args.store), snapshot=args.snapshot, tag=args.tag)
    try:
        n_frames, groups = store_info(store)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    retention = store.attrs().get("retention")
    snapshot = getattr(store, "snapshot_id", None)
    print(
        format_info(args.store, n_frames, groups, arrays=args.arrays, retention=retention, snapshot=snapshot)
    )
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "inspect", help="list topics, types, counts and rates of an MCAP file / ROS 2 bag, or a LeRobot root"
    )
    p.add_argument(
        "path", help="an .mcap file, a ROS 2 bag directory, a directory of them, or a LeRobot root"
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_inspect)
    i = subparsers.add_parser(
        "info", help="sizes on disk per group and array of a feature store, and which are current"
    )
    i.add_argument(
        "store",
        help="a store: data/stores/mw_hammer.zarr, PATH.icechunk, s3://bucket/prefix, gs://bucket/prefix",
    )
    i.add_argument("--arrays", action="store_true", help="also list every array: shape, chunks, codec, ratio")
    pin = i.add_mutually_exclusive_group()
    pin.add_argument("--snapshot", help="an Icechunk store's snapshot id (default: main's tip)")
    pin.add_argument("--tag", help="an Icechunk store's tag")
    i.set_defaults(func=_info)
