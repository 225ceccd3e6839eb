"""`soft eval-seg` and `soft eval-bc`: the paper's two evaluations (docs/eval.md)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t.strip()] if text and text != "none" else []


def _store(args: argparse.Namespace) -> Path | str | None:
    """--store as the engines take it: a path, or an s3:// / gs:// URL kept as text."""
    from pipeline.store import store_location

    return store_location(args.store) if args.store else None


def _seg(args: argparse.Namespace) -> int:
    from pipeline.eval.seg import eval_seg

    eval_seg(
        args.dataset,
        store=_store(args),
        frames=args.frames,
        overrides=args.set,
        out_dir=Path(args.out) if args.out else None,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        background_ids=_ints(args.background_ids),
        merge_ids=[_ints(g) for g in args.merge_ids],
        calibration=not args.no_calibration,
        video_episodes=args.video_episodes,
    )
    return 0


def bc_protocol(args: argparse.Namespace):
    """The eval-bc protocol of the command line: the defaults (or --quick's) with the flags given."""
    import dataclasses

    from pipeline.eval.bc import Protocol

    base = Protocol.quick() if args.quick else Protocol()
    given = {
        "demos": args.demos,
        "seeds": args.seeds,
        "first_seed": args.first_seed,
        "screen": args.screen,
        "fresh": args.fresh,
        "horizon": args.horizon,
        "envs": args.envs,
        "train_workers": args.train_workers,
        "scene_offset": args.scene_offset,
        "shifts": tuple(s.strip() for s in args.shift.split(",") if s.strip()) if args.shift else None,
        "shift_strength": args.shift_strength,
    }
    protocol = dataclasses.replace(
        base, with_state=not args.no_state, **{k: v for k, v in given.items() if v is not None}
    )
    train = {"steps": args.train_steps, "checkpoints": args.checkpoints}
    train = {k: v for k, v in train.items() if v is not None}
    if train:
        protocol = dataclasses.replace(protocol, train=dataclasses.replace(protocol.train, **train))
    return protocol


def _bc(args: argparse.Namespace) -> int:
    from pipeline.eval.bc import eval_bc

    protocol = bc_protocol(args)
    eval_bc(
        args.dataset,
        store=_store(args),
        protocol=protocol,
        feature_sets=[s.strip() for s in args.feature_sets.split(",") if s.strip()],
        calibration=not args.no_calibration,
        overrides=args.set,
        out_dir=Path(args.out) if args.out else None,
        progress=not args.no_progress,
    )
    return 0


def _probe(args: argparse.Namespace) -> int:
    if args.shift:
        from pipeline.eval.probe_shift import eval_probe_shifts

        eval_probe_shifts(
            args.dataset,
            args.shift,
            store=_store(args),
            scenes=args.shift_scenes,
            every=args.shift_every,
            scene_offset=args.scene_offset,
            strength=args.shift_strength,
            overrides=args.set,
            out_dir=Path(args.out) if args.out else None,
            progress=not args.no_progress,
        )
        return 0
    from pipeline.eval.probe import eval_probe

    eval_probe(
        args.dataset,
        store=_store(args),
        feature_sets=[s.strip() for s in args.feature_sets.split(",") if s.strip()],
        folds=args.folds,
        overrides=args.set,
        out_dir=Path(args.out) if args.out else None,
        progress=not args.no_progress,
    )
    return 0


def add_parser(subparsers) -> None:
    s = subparsers.add_parser(
        "eval-seg", help="segmentation metrics (ARI, FG-ARI, MSC) of SOFT, ODIN, MaskCut vs ground truth"
    )
    s.add_argument("--dataset", default="mw_hammer", help="registry name of a dataset with GT masks")
    s.add_argument("--store", help="store path (default data/stores/<dataset>.zarr)")
    s.add_argument("--frames", type=int, default=320, help="frames scored, evenly spaced (default 320)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a parameter")
    s.add_argument("--out", help="output folder (default data/eval/<dataset>)")
    s.add_argument("--scheduler", default="threads", help="scheduler of the pipeline run (see soft features)")
    s.add_argument(
        "--background-ids",
        default="",
        metavar="IDS",
        help="ground-truth ids scored as background, e.g. 5 or 4,7 (built-in datasets already label "
        "furniture 0)",
    )
    s.add_argument(
        "--merge-ids",
        action="append",
        default=[],
        metavar="IDS",
        help="ground-truth ids scored as one object, as the first, e.g. 4,3 (mw_hammer's gripper 3 as part "
        "of the arm 4); repeatable",
    )
    s.add_argument(
        "--video-episodes",
        type=int,
        default=6,
        help="episodes scored over time (temporal consistency, video FG-ARI), evenly spaced (default 6)",
    )
    s.add_argument(
        "--no-calibration", action="store_true", help="skip the oracle rows (oracle k, oracle fg, GT patches)"
    )
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=_seg)

    pr = subparsers.add_parser(
        "eval-probe", help="held-out linear probes: action and object positions per feature set (seconds)"
    )
    pr.add_argument(
        "--dataset", default="mw_hammer", help="registry name of a dataset with actions and state"
    )
    pr.add_argument("--store", help="store path (default data/stores/<dataset>.zarr)")
    pr.add_argument("--feature-sets", default="soft,soft_geom,flat_cls,flat_pool", help="comma-separated")
    pr.add_argument("--folds", type=int, default=5, help="episode-wise folds (default 5)")
    pr.add_argument(
        "--shift",
        metavar="NAMES",
        help="instead of the linear probes, follow the bound slots under visual shifts (any of "
        "distractors,texture,lighting,camera) on expert-driven fresh scenes (docs/eval.md)",
    )
    pr.add_argument("--shift-scenes", type=int, default=8, help="with --shift: fresh scenes (default 8)")
    pr.add_argument(
        "--shift-every", type=int, default=5, help="with --shift: picture every N expert steps (default 5)"
    )
    pr.add_argument(
        "--scene-offset", type=int, default=0, help="with --shift: scene base shift, as eval-bc's (default 0)"
    )
    pr.add_argument(
        "--shift-strength",
        type=float,
        default=1.0,
        help="with --shift: scales every shift's range (default 1)",
    )
    pr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a parameter")
    pr.add_argument("--out", help="output folder (default data/eval/<dataset>)")
    pr.add_argument("--no-progress", action="store_true")
    pr.set_defaults(func=_probe)

    b = subparsers.add_parser("eval-bc", help="behaviour-cloning success in the simulator per feature set")
    b.add_argument("--dataset", default="mw_hammer", help="mw_hammer, mw_hammer_mcap or sim_pickupcup")
    b.add_argument("--store", help="store path (default data/stores/<dataset>.zarr)")
    b.add_argument(
        "--demos", type=int, help="training demonstrations (default: mw_hammer 10, sim_pickupcup 100)"
    )
    b.add_argument("--seeds", type=int, help="seeds: demo draw, policy init, scenes (default 3; --quick 1)")
    b.add_argument(
        "--first-seed",
        type=int,
        help="run seeds N..N+seeds-1 (default 0): a suite's seeds split over runs or machines, "
        "whose rows join in one --out folder",
    )
    b.add_argument(
        "--screen", type=int, help="shared scenes per checkpoint (default 3; none with one checkpoint)"
    )
    b.add_argument("--fresh", type=int, help="fresh scenes for the chosen checkpoint (default 15; --quick 8)")
    b.add_argument(
        "--horizon", type=int, help="episode step limit (default 3 x the longest demo, at most 500)"
    )
    b.add_argument("--envs", type=int, help="environments stepped in lockstep (default 8)")
    b.add_argument(
        "--train-workers",
        type=int,
        help="processes fitting a seed's policies side by side (default 2; 1: in this process)",
    )
    b.add_argument(
        "--scene-offset",
        type=int,
        help="shift the screening and fresh scene bases by N (default 0): a confirmation on scenes "
        "no earlier run saw",
    )
    b.add_argument(
        "--shift",
        metavar="NAMES",
        help="also roll the chosen checkpoint out on the fresh scenes under visual shifts: any of "
        "distractors,texture,lighting,camera (docs/eval.md)",
    )
    b.add_argument("--shift-strength", type=float, help="scales every shift's range, in (0, 1] (default 1)")
    b.add_argument("--train-steps", type=int, help="gradient steps per policy (default 20000; --quick 5000)")
    b.add_argument(
        "--checkpoints",
        type=int,
        help="checkpoints screened per policy (default 2; --quick 1, so no screening)",
    )
    b.add_argument("--feature-sets", default="soft,soft_geom,flat_cls,flat_pool", help="comma-separated")
    b.add_argument("--no-calibration", action="store_true", help="leave out the blind and oracle rows")
    b.add_argument("--no-state", action="store_true", help="feature only, no proprioception (paper eq. 2)")
    b.add_argument(
        "--quick",
        action="store_true",
        help="a smoke check: one seed, one checkpoint at 5k steps, 8 fresh scenes (docs/eval.md)",
    )
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a parameter")
    b.add_argument("--out", help="output folder (default data/eval/<dataset>)")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(func=_bc)
