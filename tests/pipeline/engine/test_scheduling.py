"""Routing tasks to GPU workers on a Dask cluster (run.gpu_resource): which tasks ask for the
resource, and the refusals that keep a run from waiting for ever on a worker nobody started."""

from __future__ import annotations

import pytest

from pipeline.core.errors import ConfigError
from pipeline.engine.config import RunParams, build_config
from pipeline.engine.registry import all_stages
from pipeline.engine.runner import gpu_resources
from pipeline.engine.scheduling import check_scheduler, execute_graph


def test_the_resource_needs_a_cluster_scheduler():
    for scheduler in ("threads", "processes", "distributed"):
        with pytest.raises(ConfigError, match=r"tcp://HOST:PORT.*--resources GPU=1"):
            check_scheduler(scheduler, "GPU")
    check_scheduler("tcp://10.0.0.1:8786", "GPU")
    check_scheduler("threads", "")


def test_a_resource_name_is_checked():
    with pytest.raises(ConfigError, match="run.gpu_resource must be a Dask resource name"):
        RunParams(gpu_resource="GPU=1")
    assert RunParams(gpu_resource="gpu_a100").gpu_resource == "gpu_a100"


def test_tasks_of_stages_with_a_device_ask_for_one_unit(registry):
    config = build_config("tiny", list(all_stages()), ["run.gpu_resource=GPU"])
    keys = [("chunk", s, 0) for s in config.stage_params] + [("fit", "background"), ("fit", "bind")]
    asked = gpu_resources(config, keys)
    assert {k[1] for k in asked} == {"attend", "background", "cluster", "refine", "odin", "maskcut"}
    assert all(r == {"GPU": 1} for r in asked.values())
    assert ("fit", "background") in asked and ("fit", "bind") not in asked
    assert gpu_resources(build_config("tiny", list(all_stages()), []), keys) is None


def _one(x: int) -> int:
    return x + 1


def _run_on(cluster, graph: dict) -> dict[str, float]:
    keys = list(graph)
    frames = {k: ("attend", 1) for k in keys}
    resources = {k: {"GPU": 1} for k in keys}
    return execute_graph(
        graph, keys, frames, {"attend": 1}, cluster.scheduler_address, 1, False, resources=resources
    )


def test_a_resource_no_worker_offers_is_refused_before_anything_runs():
    from distributed import LocalCluster

    graph = {("chunk", "attend", 0): (_one, 1)}
    plain = LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None)
    with plain, pytest.raises(ConfigError, match=r"offers the Dask resource GPU .*--resources GPU=1"):
        _run_on(plain, graph)
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None, resources={"GPU": 1}
    ) as gpu:
        assert set(_run_on(gpu, graph)) == {"attend"}


def _bad_frame(x: int) -> int:
    raise ValueError(f"episode 0 frame {x}: not decodable")


@pytest.mark.parametrize("n_good", [0, 3])
def test_a_failing_task_on_a_cluster_raises_its_own_error_not_a_cancellation(n_good):
    """The runner cancels the rest of a graph when a task fails; the failed task's own error (which
    names the file, episode or frame) is what the user sees, not 'cancelled for reason: unknown'."""
    from distributed import LocalCluster

    graph = {("chunk", "ingest", 0): (_bad_frame, 7)}
    graph.update({("chunk", "ingest", i): (_one, i) for i in range(1, 1 + n_good)})
    keys = list(graph)
    frames = {k: ("ingest", 1) for k in keys}
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None)
    with cluster, pytest.raises(ValueError, match="episode 0 frame 7: not decodable"):
        execute_graph(graph, keys, frames, {"ingest": len(keys)}, cluster.scheduler_address, 1, False)
