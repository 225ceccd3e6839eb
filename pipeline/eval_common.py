"""What the evaluations (eval-seg, eval-probe, eval-bc) share: bringing a store up to date
and naming ground-truth objects."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any


def up_to_date_store(
    config: Any,
    store: Path | None,
    *,
    scheduler: str = "threads",
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> Path:
    """Run the pipeline (as `soft features` does) on `store` (default data/stores/<dataset>.zarr)."""
    from pipeline.cli import default_store
    from pipeline.dataset_source import open_source
    from pipeline.runner import run

    path = Path(store) if store else default_store(config.dataset.name)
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
    import zarr

    from pipeline.builtin.writer import GT_STORE

    root = config.dataset.settings.get("root")
    path = Path(str(root)) / GT_STORE if root else None
    if path is None or not path.exists():
        return {}
    names = dict(zarr.open_group(str(path), mode="r").attrs).get("names", {})
    return {int(k): str(v) for k, v in names.items()}
