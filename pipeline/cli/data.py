"""`soft data --dataset NAME [--set episodes=N] [--out DIR]`: generate a built-in dataset.

Reuses a complete dataset with the same options, resumes an interrupted one,
and prints where the data, the GT masks and the contact sheet are.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _with_sets(dataset: str, items: list[str]):
    """The registry entry with the `--set` generator options applied by the one KEY=VALUE parser
    (`soft features` reads the same items alike: typed as TOML reads them, checked against the
    generator's options). `options.KEY` and `dataset.options.KEY` are accepted too."""
    from pipeline.engine.config import build_config, split_override

    sets = []
    for item in items:
        key, value = split_override(item, "episodes=5")
        sets.append(f"{key.removeprefix('options.').removeprefix('dataset.options.')}={value}")
    return build_config(dataset, [], sets).dataset


def _data(args: argparse.Namespace) -> int:
    from pipeline.builtin import BuiltinError, ensure_generated, known
    from pipeline.builtin.writer import CONTACT_SHEET, GT_STORE, read_marker
    from pipeline.engine.config import load_dataset

    entry = load_dataset(args.dataset)
    if entry.kind != "builtin":
        raise BuiltinError(
            f"dataset {args.dataset!r} ({entry.file}) is kind {entry.kind!r}, not generated here; "
            f"built-in datasets: {', '.join(known())}"
        )
    entry = _with_sets(args.dataset, args.set)
    root = Path(args.out) if args.out else Path(entry.settings["root"]).expanduser()
    options = entry.options
    path = ensure_generated(entry.settings["generator"], root, options=options, force=args.force)
    info = read_marker(path) or {}
    print(f"{args.dataset}: {path}")
    print(
        f"  episodes {info.get('episodes')}, frames {info.get('frames')}, "
        f"expert success {info.get('episodes')}/{info.get('attempts')} attempts"
    )
    print(f"  ground truth {path / GT_STORE}  ids {info.get('gt_names')}")
    print(f"  contact sheet {path / CONTACT_SHEET}")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("data", help="generate a built-in simulated dataset (cached, resumable)")
    p.add_argument("--dataset", default="mw_hammer", help="registry name of a builtin dataset")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="generator option")
    p.add_argument("--out", help="output folder (default: the entry's root)")
    p.add_argument("--force", action="store_true", help="replace a dataset generated with other options")
    p.set_defaults(func=_data)
