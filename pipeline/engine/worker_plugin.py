"""The Dask worker plugin the runner registers on every distributed run (its own module, so a
threads or processes run never imports distributed)."""

from __future__ import annotations

from typing import Any

from distributed import WorkerPlugin


class WarmUpPlugin(WorkerPlugin):
    """Each worker process imports what tasks import lazily (tasks.warm_up) before its first task;
    workers that join the cluster later run it when they join."""

    def setup(self, worker: Any) -> None:
        from pipeline.engine.tasks import warm_up

        warm_up()
