"""`soft`: the command line. `soft features` runs the pipeline; other commands register themselves."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import logging
import sys

DEFAULT_DATASET = "mw_hammer"
# Modules exposing add_parser(subparsers) for further commands.
COMMAND_MODULES: list[str] = [
    "pipeline.cli.inspect",
    "pipeline.cli.data",
    "pipeline.cli.show",
    "pipeline.cli.export",
    "pipeline.cli.eval",
    "pipeline.cli.versions",
]


def _features(args: argparse.Namespace) -> int:
    from pipeline.engine.config import build_config
    from pipeline.engine.dataset_source import open_source
    from pipeline.engine.registry import all_stages
    from pipeline.engine.runner import run
    from pipeline.store import default_store, store_location

    config = build_config(args.dataset, list(all_stages()), args.set)
    source = open_source(config.dataset, on_error=args.on_error, progress=not args.no_progress)
    store = store_location(args.store) if args.store else default_store(args.dataset)
    report = run(
        config,
        store,
        source,
        only=args.only,
        from_stage=args.from_stage,
        force=args.force,
        dry_run=args.dry_run,
        scheduler=args.scheduler,
        progress=not args.no_progress,
    )
    if not args.dry_run and not args.no_report:
        from pipeline.store import open_store
        from pipeline.viz.masks import default_report_dir, write_report

        dropped = open_store(store).dropped_note("frames/image")
        if dropped:
            print(f"contact sheet: not written ({dropped})")
        elif sum(r.chunks_run for r in report.stages) or not default_report_dir(store).exists():
            print(f"contact sheet: {write_report(store)}")
    return 0


def _params(args: argparse.Namespace) -> int:
    from pipeline.engine.config import RunParams
    from pipeline.engine.registry import all_stages

    sections = [("run", RunParams())] + [(s.name, s.params()) for s in all_stages()]
    for name, obj in sections:
        if args.stage and name != args.stage:
            continue
        print(f"[{name}]")
        _print_fields(obj, "")
    return 0


def _print_fields(obj, prefix: str) -> None:
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _print_fields(value, f"{prefix}{f.name}.")
            continue
        note = f.metadata.get("help", "")
        fp = "" if f.metadata.get("fingerprint", True) else " (does not trigger a recompute)"
        print(f"  {prefix}{f.name} = {value!r}  {note}{fp}".rstrip())


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="soft", description="Object-centric feature stores from robot demonstrations."
    )
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("features", help="compute (or bring up to date) a dataset's feature store")
    f.add_argument("--dataset", default=DEFAULT_DATASET, help=f"registry name (default {DEFAULT_DATASET})")
    f.add_argument(
        "--store",
        help="store path (default data/stores/<dataset>.zarr); s3://bucket/prefix, gs://bucket/prefix or "
        "a path ending in .icechunk: an Icechunk store (docs/store.md)",
    )
    f.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a parameter")
    f.add_argument("--only", metavar="STAGE", help="run only this stage (its inputs must be up to date)")
    f.add_argument("--from", dest="from_stage", metavar="STAGE", help="recompute this stage and all after it")
    f.add_argument("--force", action="store_true", help="recompute every stage (or the --only stage)")
    f.add_argument("--dry-run", action="store_true", help="print what would run, and why; change nothing")
    f.add_argument(
        "--scheduler",
        default="threads",
        help="threads (default), processes, distributed (a LocalCluster) or tcp://HOST:PORT",
    )
    f.add_argument(
        "--on-error", choices=("raise", "skip"), default="raise", help="bad episodes: stop, or skip them"
    )
    f.add_argument("--no-progress", action="store_true", help="no progress bars")
    f.add_argument("--no-report", action="store_true", help="do not write the contact sheet <store>.report/")
    f.set_defaults(func=_features)
    pp = sub.add_parser("params", help="list every stage's parameters with defaults")
    pp.add_argument("stage", nargs="?")
    pp.set_defaults(func=_params)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return p


def _quiet_libraries() -> None:
    # lerobot logs a multi-line torchcodec traceback when it picks its video backend; we decode with PyAV.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)


def main(argv: list[str] | None = None) -> int:
    from pipeline.cli.errors import USER_ERRORS

    _quiet_libraries()
    args = parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; run the same command again to resume", file=sys.stderr)
        return 130
