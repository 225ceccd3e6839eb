"""What the evaluations (eval-seg, eval-probe, eval-bc) share: bringing a store up to date
and naming ground-truth objects."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any


def up_to_date_store(
    config: Any,
    store: Path | str | None,
    *,
    scheduler: str = "threads",
    progress: bool = True,
    echo: Callable[[str], None] = print,
    retention: str | None = None,
) -> Path | str:
    """Run the pipeline (as `soft features` does) on `store` (default data/stores/<dataset>.zarr; a
    directory or an Icechunk store: PATH.icechunk, s3://bucket/prefix, gs://bucket/prefix).

    `retention`: the most compact retention this evaluation can read ("all": it reads the backbone's
    tensors). Unless the user set `run.retention`, a store kept more compact is restored to it first;
    one that keeps more stays as it is.
    """
    import dataclasses

    from pipeline.engine.dataset_source import open_source
    from pipeline.engine.runner import effective_retention, run
    from pipeline.store import default_store, open_store, store_location
    from schemas.specs import RETENTION

    path = store_location(store) if store else default_store(config.dataset.name)
    if retention and config.run.retention is None:
        now = effective_retention(None, open_store(path))
        if not RETENTION[now] <= RETENTION[retention]:
            echo(f"{path}: retention {now} -> {retention}; this evaluation reads arrays {now} drops")
            config = dataclasses.replace(config, run=dataclasses.replace(config.run, retention=retention))
    run(
        config,
        path,
        open_source(config.dataset, progress=progress),
        scheduler=scheduler,
        progress=progress,
        echo=echo,
    )
    return path


def dataset_gt_names(config: Any) -> dict[int, str]:
    """GT id -> object name from a built-in dataset's GT sidecar, when there is one."""
    from pipeline.builtin.writer import read_gt_names

    root = config.dataset.settings.get("root")
    return read_gt_names(Path(str(root))) if root else {}
