"""`soft show ...`: pictures of a store. One module registers the `show` command and its sub-commands
(`attention` from pipeline/viz/attention.py, `masks` and `report` from pipeline/viz/masks.py)."""

from __future__ import annotations


def show_subparsers(subparsers):
    """The `show` command's sub-parser action, created once. The action is kept on the parser as
    `soft_subcommands`, the convention pipeline/viz/attention.py's add_parser follows too."""
    show = subparsers.choices.get("show") or subparsers.add_parser("show", help="render pictures of a store")
    sub = getattr(show, "soft_subcommands", None)
    if sub is None:
        sub = show.add_subparsers(dest="show_what", required=True)
        show.soft_subcommands = sub
    return sub


def add_parser(subparsers) -> None:
    import pipeline.viz.attention as attention
    import pipeline.viz.masks as masks

    sub = show_subparsers(subparsers)
    attention.add_parser(subparsers)  # registers itself under the same `show` (soft_subcommands)
    masks.add_parser(sub)
