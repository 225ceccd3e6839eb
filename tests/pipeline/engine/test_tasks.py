"""Task-level guarantees: the first-import race between a task that imports pandas and one that
runs KMeans, made deterministic (an import hook holds pandas half-initialised until the KMeans
thread has run), and the thread pools a stage's compute runs with."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

# Runs in a fresh interpreter. Thread A imports pandas through a hook that, once pandas is in
# sys.modules but before its body runs, waits until thread B has finished its KMeans (or 20 s).
# Thread B runs stages.spectral.kmeans_labels while pandas is half-initialised, the window a
# worker's first tasks hit. argv[1] == "warm": call tasks.warm_up() before the threads start.
SCRIPT = textwrap.dedent(
    """
    import importlib.abc, importlib.util, sys, threading
    import numpy as np

    half_loaded = threading.Event()
    kmeans_done = threading.Event()

    class Hold(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "pandas":
                return None
            sys.meta_path.remove(self)
            spec = importlib.util.find_spec("pandas")
            run = spec.loader.exec_module
            def exec_module(module):
                half_loaded.set()
                kmeans_done.wait(20)
                run(module)
            spec.loader.exec_module = exec_module
            return spec

    from stages.spectral import kmeans_labels
    from pipeline.engine import tasks
    assert "pandas" not in sys.modules, "pandas already imported: the script tests nothing"
    if sys.argv[1] == "warm":
        tasks.warm_up()
    sys.meta_path.insert(0, Hold())
    errors = []

    def import_pandas():
        import pandas  # noqa: F401

    def cluster():
        half_loaded.wait(0 if "pandas" in sys.modules and sys.argv[1] == "warm" else 20)
        try:
            kmeans_labels(np.random.default_rng(0).normal(size=(40, 3)), 3, seed=0)
        except Exception as e:
            errors.append(f"{type(e).__name__}: {e}")
        finally:
            kmeans_done.set()

    threads = [threading.Thread(target=import_pandas), threading.Thread(target=cluster)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(errors[0] if errors else "ok")
    """
)


def run_script(mode: str) -> str:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, timeout=400, check=True
    )
    return out.stdout.strip().splitlines()[-1]


def test_warm_up_closes_the_pandas_first_import_race():
    assert run_script("warm") == "ok"


def test_without_warm_up_the_script_reproduces_the_race():
    """The hook makes the race certain, so the warm run above is a test that can fail."""
    assert "partially initialized module 'pandas'" in run_script("cold")


def test_warm_up_imports_every_stage_module_once_per_process():
    """Stage modules are loaded lazily (the registry), so a worker's first two tasks could load one
    together; warm_up loads them all, and scikit-learn with them, before any task runs."""
    script = (
        "import sys; from pipeline.engine import tasks, registry; import stages\n"
        "before = [m for m in stages.STAGE_MODULES if f'stages.{m}' in sys.modules]\n"
        "tasks.warm_up(); tasks.warm_up()\n"
        "after = [m for m in stages.STAGE_MODULES if f'stages.{m}' not in sys.modules]\n"
        "print(len(before), after, 'sklearn.cluster' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=400, check=True
    )
    n_before, rest = out.stdout.split(" ", 1)
    assert rest.strip() == "[] True"
    assert int(n_before) < len(__import__("stages").STAGE_MODULES)  # the test does test something


def test_call_stage_runs_compute_on_one_blas_and_openmp_thread_and_restores_them():
    """The stage contract holds for an online batch too (it runs in the caller's process), and the
    caller's pools are as they were afterwards."""
    from dataclasses import dataclass

    import numpy as np
    from sklearn.cluster import KMeans  # noqa: F401  (loads scikit-learn's OpenMP runtime)
    from threadpoolctl import threadpool_info, threadpool_limits

    from pipeline.core.stage import Stage
    from pipeline.engine.tasks import call_stage

    @dataclass(frozen=True)
    class NoParams:
        pass

    seen = []

    def compute(params, inputs, state):
        seen.append({(i["user_api"], i["filepath"]): i["num_threads"] for i in threadpool_info()})
        return {"cluster/n_objects": np.zeros(3, np.int16)}

    stage = Stage("probe", NoParams, (), ("cluster/n_objects",), compute)

    def pools():
        return {(i["user_api"], i["filepath"]): i["num_threads"] for i in threadpool_info()}

    with threadpool_limits(limits=2):  # what a 2-core caller has
        before = pools()
        assert {"blas", "openmp"} <= {api for api, _ in before}
        if min(before.values()) < 2:
            pytest.skip("the thread pools here cannot hold 2 threads, so a limit to 1 is not observable")
        out = call_stage(stage, NoParams(), {}, {}, 3, "3 test frames")
        after = pools()
    assert out["cluster/n_objects"].shape == (3,)
    assert set(seen[0].values()) == {1}
    assert after == before
