"""The runner on a real LeRobot dataset: fresh re-runs, incremental recompute, resume, schedulers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from fixtures_data import FAST_STORE, build_store

from pipeline.engine.config import ConfigError, build_config
from pipeline.engine.dataset_source import open_source
from pipeline.engine.registry import all_stages, downstream_of
from pipeline.engine.runner import run
from pipeline.store import Store
from pipeline.store.lock import LockError
from schemas import SchemaError

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone

FAST = list(FAST_STORE)
features = build_store


def arrays(store) -> dict[str, np.ndarray]:
    g = zarr.open_group(str(store), mode="r")
    return {f"{gn}/{an}": a[...] for gn, grp in g.groups() for an, a in grp.arrays()}


def test_first_run_writes_every_stage_and_rerun_is_fresh(registry, tmp_path):
    store = tmp_path / "s.zarr"
    first = features("tiny", store)
    ran = [r for r in first.stages if r.status != "disabled"]
    assert ran and all(r.status == "new" for r in ran)
    assert first.chunks_run("ingest") == 5
    g = zarr.open_group(str(store), mode="r")
    assert g["frames/image"].shape == (20, 56, 56, 3)
    np.testing.assert_array_equal(g["frames/episode_index"][:], np.repeat([0, 1], 10))
    np.testing.assert_array_equal(g["episodes/from"][:], [0, 10])
    assert g.attrs["dataset"] == "tiny"
    assert g.attrs["config"]["stages"]["ingest"]["size"] == 56
    second = features("tiny", store)
    assert all(r.status in ("fresh", "disabled") for r in second.stages)
    assert sum(r.chunks_run for r in second.stages) == 0


def test_parameter_change_recomputes_that_stage_and_downstream_only(registry, tmp_path):
    store = tmp_path / "s.zarr"
    features("tiny", store)
    report = features("tiny", store, ["ingest.size=16"])
    affected = downstream_of("ingest")
    for r in report.stages:
        if r.status == "disabled":
            continue
        if r.stage in affected:
            assert r.status == "recomputed" and r.chunks_run == 5, r
        else:
            assert r.status == "fresh" and r.chunks_run == 0, r
    assert zarr.open_group(str(store), mode="r")["frames/image"].shape == (20, 16, 16, 3)


def test_execution_settings_do_not_recompute(registry, tmp_path):
    store = tmp_path / "s.zarr"
    features("tiny", store)
    assert features("tiny", store, ["run.workers=1"]).chunks_run("ingest") == 0


def test_dry_run_touches_nothing(registry, tmp_path):
    store = tmp_path / "s.zarr"
    report = features("tiny", store, dry_run=True)
    assert report.dry_run and report.chunks_run("ingest") == 5
    assert not store.exists() and not Store(store).work.exists()


def test_force_and_from(registry, tmp_path):
    store = tmp_path / "s.zarr"
    features("tiny", store)
    assert features("tiny", store, force=True).chunks_run("ingest") == 5
    assert features("tiny", store, from_stage="ingest").status("ingest") == "recomputed"
    with pytest.raises(ConfigError, match="no such stage"):
        features("tiny", store, from_stage="nosuch")


# The child of the kill -9 test: `soft features`, with the chunk marker wrapped so that the worker
# stops after its KILL_AT-th chunk is marked done and says so on stdout; the test kills it on that
# line (an event, not a polling deadline), so the kill always lands between two chunks.
KILL_AT = 5
KILLABLE_FEATURES = """
import sys, time
from pipeline.engine import tasks
marked = tasks.mark_chunk_done
done = []

def mark_then_wait(root, chunk):
    marked(root, chunk)
    done.append(chunk)
    if len(done) == int(sys.argv[1]):
        print("marked", len(done), flush=True)
        time.sleep(600)

tasks.mark_chunk_done = mark_then_wait
from pipeline.cli import main
sys.exit(main(sys.argv[2:]))
"""


def test_sigkill_mid_stage_then_rerun_runs_only_missing_chunks(registry, tmp_path, tiny_lerobot_long):
    """Kill `soft features` with SIGKILL while it writes chunks; the re-run finishes the rest."""
    import os
    import signal
    import subprocess
    import sys

    registry("long", f'kind = "lerobot"\nroot = "{tiny_lerobot_long}"\nrepo_id = "test/soft_long"\n')
    store = tmp_path / "s.zarr"
    sets = ["run.chunk_frames=2", "run.workers=1", "ingest.size=224"]
    args = ["features", "--dataset", "long", "--store", str(store), "--no-progress", "--only", "ingest"]
    for s_ in sets:
        args += ["--set", s_]
    cmd = [sys.executable, "-c", KILLABLE_FEATURES, str(KILL_AT), *args]
    proc = subprocess.Popen(
        cmd, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    line = proc.stdout.readline()  # blocks until the worker has marked KILL_AT chunks (or the run died)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert line.strip() == f"marked {KILL_AT}", proc.stderr.read()[-2000:]
    assert proc.returncode == -signal.SIGKILL
    markers = Store(store).work / "building"
    assert sum(1 for _ in markers.glob("ingest-*/chunks/[0-9]*")) == KILL_AT
    assert not (store / "frames").exists()  # nothing half-built was published

    config = build_config("long", list(all_stages()), sets)
    source = open_source(config.dataset, progress=False)
    report = run(config, store, source, only="ingest", progress=False, echo=lambda s: None)
    n_chunks = 100  # 4 episodes x 50 frames, 2 frames a chunk
    assert report.status("ingest") == "resumed"
    assert report.chunks_run("ingest") == n_chunks - KILL_AT

    reference = tmp_path / "ref.zarr"
    run(config, reference, source, only="ingest", progress=False, echo=lambda s: None)
    xa, xb = arrays(store), arrays(reference)
    assert xa.keys() == xb.keys()
    for k in xa:
        np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)


def test_schema_version_mismatch_refused(registry, tmp_path):
    store = tmp_path / "s.zarr"
    features("tiny", store)
    g = zarr.open_group(str(store), mode="a")
    g.attrs["schema_version"] = 0
    with pytest.raises(SchemaError, match="rebuild"):
        features("tiny", store)


def test_held_lock_refuses_and_keeps_store(registry, tmp_path):
    import os
    import socket
    import time

    store = tmp_path / "s.zarr"
    features("tiny", store)
    before = arrays(store)
    lock = Store(store).work / "lock"
    lock.write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}))
    with pytest.raises(LockError, match=f"pid {os.getpid()}"):
        features("tiny", store, ["ingest.size=16"])
    after = arrays(store)
    assert before.keys() == after.keys()
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])


def test_missing_source_path_named(registry, tmp_path):
    registry("gone", f'kind = "lerobot"\nroot = "{tmp_path}/nowhere"\n')
    with pytest.raises(ConfigError, match="nowhere"):
        features("gone", tmp_path / "s.zarr")
    assert not (tmp_path / "s.zarr").exists()


@pytest.fixture(scope="module")
def threaded_store(tmp_path_factory, tiny_lerobot):
    """The tiny dataset's store from the threads scheduler: what every other scheduler must write."""
    tmp = tmp_path_factory.mktemp("threaded")
    (tmp / "tiny.toml").write_text(
        f'kind = "lerobot"\nroot = "{tiny_lerobot}"\nrepo_id = "test/soft_fixture"\n'
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(tmp))
        features("tiny", tmp / "threads.zarr", scheduler="threads")
    return arrays(tmp / "threads.zarr")


def assert_same_arrays(expected: dict[str, np.ndarray], store) -> None:
    got = arrays(store)
    assert got.keys() == expected.keys()
    for k in expected:
        np.testing.assert_array_equal(got[k], expected[k], err_msg=k)


def test_the_processes_scheduler_gives_the_threaded_arrays(registry, tmp_path, threaded_store):
    features("tiny", tmp_path / "p.zarr", sets=["run.workers=2"], scheduler="processes")
    assert_same_arrays(threaded_store, tmp_path / "p.zarr")


@pytest.mark.parametrize("threads_per_worker", [1, 2])
def test_a_two_process_local_cluster_gives_the_threaded_arrays(
    registry, tmp_path, threaded_store, threads_per_worker
):
    """--scheduler distributed: a LocalCluster of 2 worker processes writes the threaded run's store."""
    sets = ["run.workers=2", f"run.threads_per_worker={threads_per_worker}"]
    features("tiny", tmp_path / "d.zarr", sets=sets, scheduler="distributed")
    assert_same_arrays(threaded_store, tmp_path / "d.zarr")


def test_a_dask_scheduler_and_two_workers_over_tcp_give_the_threaded_arrays(
    registry, tmp_path, threaded_store
):
    """`dask scheduler` and two `dask worker` processes on 127.0.0.1, reached at their tcp:// address."""
    from fixtures_data import tcp_cluster

    with tcp_cluster(tmp_path) as address:
        assert address.startswith("tcp://127.0.0.1:")
        features("tiny", tmp_path / "t.zarr", scheduler=address)
    assert_same_arrays(threaded_store, tmp_path / "t.zarr")


# The preload of the GPU-routing test: every chunk or fit task appends "stage pid" to one log.
LOG_TASKS = """
import os
import pipeline.engine.tasks as tasks

LOG = {log!r}
run_chunk = tasks.__dict__.setdefault("_unlogged_run_chunk", tasks.run_chunk)
run_fit = tasks.__dict__.setdefault("_unlogged_run_fit", tasks.run_fit)

def _note(job):
    with open(LOG, "a") as f:
        f.write(f"{{job.stage}} {{os.getpid()}}\\n")

def run_chunk_logged(job, *deps):
    _note(job)
    return run_chunk(job, *deps)

def run_fit_logged(job, *deps):
    _note(job)
    return run_fit(job, *deps)

tasks.run_chunk, tasks.run_fit = run_chunk_logged, run_fit_logged
"""


def test_gpu_stages_run_only_on_the_workers_that_offer_the_resource(registry, tmp_path, threaded_store):
    """run.gpu_resource=GPU on a cluster of one `--resources GPU=1` worker and one plain worker:
    every task of attend, cluster, refine and the baselines runs on the GPU worker; the arrays are
    the threaded run's."""
    import os

    from distributed import Client
    from fixtures_data import tcp_cluster

    log, preload = tmp_path / "tasks.log", tmp_path / "log_tasks.py"
    preload.write_text(LOG_TASKS.format(log=str(log)))
    args = [["--resources", "GPU=1"], []]
    with tcp_cluster(tmp_path / "c", preload=preload, worker_args=args) as address:
        with Client(address, timeout="60s") as client:
            pids = client.run(os.getpid)  # worker address -> its process
            workers = client.scheduler_info()["workers"]
            gpu_pids = {pids[a] for a, w in workers.items() if (w.get("resources") or {}).get("GPU")}
        features("tiny", tmp_path / "g.zarr", sets=["run.gpu_resource=GPU"], scheduler=address)
    assert len(gpu_pids) == 1
    ran = [line.split() for line in log.read_text().splitlines()]
    on_device = {"attend", "cluster", "refine", "odin", "maskcut"}  # FAST_STORE turns background off
    assert {stage for stage, _ in ran} >= on_device | {"ingest", "describe"}
    assert all(int(pid) in gpu_pids for stage, pid in ran if stage in on_device), ran
    assert_same_arrays(threaded_store, tmp_path / "g.zarr")


def test_a_run_leaves_the_blas_pool_as_it_found_it(registry, tmp_path):
    """Tasks pin BLAS to one thread; an in-process cluster's tasks run in this process, and the
    run must give the pool back for whatever runs next."""
    from distributed import LocalCluster
    from threadpoolctl import threadpool_info, threadpool_limits

    with threadpool_limits(limits=2):
        before = [p["num_threads"] for p in threadpool_info()]
        with LocalCluster(
            n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None
        ) as cluster:
            features("tiny", tmp_path / "b.zarr", scheduler=cluster.scheduler_address)
        assert [p["num_threads"] for p in threadpool_info()] == before


def test_unknown_scheduler(registry, tmp_path):
    with pytest.raises(ConfigError, match="unknown scheduler"):
        features("tiny", tmp_path / "s.zarr", scheduler="gpu-farm")
    assert not (tmp_path / "s.zarr").exists()


def test_bad_episode_stops_or_is_skipped_and_listed(registry, tmp_path):
    from fixtures_data import make_lerobot_dataset

    from pipeline.sources.base import SourceError

    root = make_lerobot_dataset(
        tmp_path / "nan_ds",
        episodes=3,
        frames=6,
        size=(32, 32),
        actions_override={(1, 3): np.full(4, np.nan, dtype=np.float32)},
    )
    registry("nan", f'kind = "lerobot"\nroot = "{root}"\nrepo_id = "test/soft_fixture"\n')
    store = tmp_path / "s.zarr"
    with pytest.raises(SourceError) as e:
        features("nan", store)
    assert "episode 1" in str(e.value) and "frame 3" in str(e.value)
    assert not store.exists()

    config = build_config("nan", list(all_stages()), FAST)
    source = open_source(config.dataset, on_error="skip", progress=False)
    lines = []
    report = run(config, store, source, only="ingest", progress=False, echo=lines.append)
    assert any("episode 1" in s for s in report.skipped)
    assert "skipped:" in lines[-1]
    g = zarr.open_group(str(store), mode="r")
    np.testing.assert_array_equal(g["episodes/index"][:], [0, 2])
    assert g["frames/image"].shape[0] == 12
    assert any("episode 1" in s for s in g.attrs["skipped"])


def test_failing_stage_keeps_finished_stages_and_the_earlier_store(registry, tmp_path):
    """background's fit fails on these 16 px gradient images (no background patches): the stages that
    finished are published, the failing one and its downstream are not, and a re-run reuses them."""
    from pipeline.engine.tasks import StageError

    store = tmp_path / "s.zarr"
    with pytest.raises(StageError, match="background failed fitting"):
        features("tiny", store, ["background.enabled=true", "ingest.size=16"])
    g = zarr.open_group(str(store), mode="r")
    assert {"frames", "attend"} <= set(g.group_keys())  # the fit waited for every attend chunk
    assert not {"background", "cluster", "bind"} & set(g.group_keys())
    report = features("tiny", store, ["ingest.size=16"])
    assert report.status("ingest") == "fresh" and report.status("attend") == "fresh"
    assert report.status("cluster") == "new"


def test_a_run_that_failed_after_resizing_ingest_leaves_a_store_the_next_run_rebuilds(registry, tmp_path):
    """The failing run above, on a store built before at another size: it publishes ingest and attend
    at 16 px and fails in background, so the store holds 56 px masks from the earlier run beside
    16 px frames. Those groups are stale (built on an ingest no longer published), so the next run
    rebuilds them instead of refusing the store's shapes."""
    from pipeline.engine.tasks import StageError
    from pipeline.store import open_store

    store = tmp_path / "s.zarr"
    features("tiny", store)
    with pytest.raises(StageError, match="background failed fitting"):
        features("tiny", store, ["background.enabled=true", "ingest.size=16"])
    stale = open_store(store).stale_groups()
    assert {"cluster", "refine", "bind"} <= stale and not {"frames", "attend"} & stale
    report = features("tiny", store, ["ingest.size=16"])
    assert report.status("ingest") == "fresh" and report.status("attend") == "fresh"
    assert report.status("refine") == "recomputed"
    assert open_store(store).stale_groups() == set()
    g = zarr.open_group(str(store), mode="r")
    assert g["refine/masks"].shape[1:] == g["frames/image"].shape[1:3]


def test_motion_is_off_by_default_and_turning_it_on_reruns_only_the_stages_that_use_it(registry, tmp_path):
    """stage motion (opt-in) writes one moving fraction per patch. track reads it; cluster only with
    motion_cut < 1 (`Stage.uses_optional`), so switching motion on rebuilds motion and track, never
    attend, nor cluster and what is built on it until a cut asks for the cue."""
    store = tmp_path / "s.zarr"
    keep = [*FAST, "run.retention=all"]  # attend's rollout stays: cluster reruns without restoring it
    first = features("tiny", store, keep)
    assert first.status("motion") == "disabled"
    assert "motion" not in zarr.open_group(str(store), mode="r")
    on = features("tiny", store, [*keep, "motion.enabled=true"])
    assert on.status("attend") == "fresh" and on.status("motion") == "new"
    assert on.status("track") == "recomputed"
    assert {on.status(s) for s in ("cluster", "refine", "describe", "bind")} == {"fresh"}
    g = zarr.open_group(str(store), mode="r")
    moving = g["motion/moving"][...]
    n = int(np.prod(g["attend/grid_shape"][0]))
    assert moving.shape == (g["frames/image"].shape[0], n)
    # the tiny fixture's frames change in most cells from one to the next: the fit takes neither
    # episode for a video, so no frame has a cue
    assert g["motion/fit/episodes"].shape == (2,) and not g["motion/fit/video"][...].any()
    assert np.isnan(moving).all()
    # taken as a video whatever its steps, it gets fractions in [0, 1] (NaN only where a frame
    # changed in most cells); cluster, which does not read them, stays fresh
    video = features("tiny", store, [*keep, "motion.enabled=true", "motion.max_step_change=1"])
    assert video.status("motion") == "recomputed" and video.status("cluster") == "fresh"
    g = zarr.open_group(str(store), mode="r")
    assert g["motion/fit/video"][...].all()
    moving = g["motion/moving"][...].astype(np.float32)
    assert np.isfinite(moving).any()
    assert (moving[np.isfinite(moving)] >= 0).all() and (moving[np.isfinite(moving)] <= 1).all()
    cut = features(
        "tiny", store, [*keep, "motion.enabled=true", "motion.max_step_change=1", "cluster.motion_cut=0.5"]
    )
    assert cut.status("motion") == "fresh" and cut.status("cluster") == "recomputed"
