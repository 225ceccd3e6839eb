"""`soft inspect PATH`: topics, types, counts and rates of an MCAP file or bag; features of a LeRobot root."""

from __future__ import annotations

import argparse
import json


def _inspect(args: argparse.Namespace) -> int:
    from pipeline.sources.inspect import format_report, inspect_path

    report = inspect_path(args.path)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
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
