"""`soft export-lerobot`: the source LeRobot dataset plus feature sets, for LeRobot's own trainers."""

from __future__ import annotations

import argparse


def _export(args: argparse.Namespace) -> int:
    from pipeline.consumers.export_lerobot import export_lerobot, feature_key

    features = [f.strip() for f in args.features.split(",") if f.strip()]
    out = export_lerobot(args.store, args.out, features, repo_id=args.repo_id, overwrite=args.overwrite)
    keys = ", ".join(feature_key(f) for f in features)
    print(f"wrote {out} (features {keys})")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "export-lerobot", help="write the source LeRobot dataset plus feature sets as per-frame features"
    )
    p.add_argument("--store", required=True, help="the feature store (a .zarr directory)")
    p.add_argument("--out", required=True, help="directory of the new LeRobot dataset")
    p.add_argument(
        "--features", default="soft", help="comma-separated feature sets (default soft), e.g. soft,flat_cls"
    )
    p.add_argument("--repo-id", help="repo id of the new dataset (default <source repo id>_soft)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing LeRobot dataset at --out")
    p.set_defaults(func=_export)
