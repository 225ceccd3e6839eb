"""Small real datasets, generated once per test session (real MuJoCo renders, lerobot's writer)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def builtin_root(tmp_path_factory):
    return tmp_path_factory.mktemp("builtin")


@pytest.fixture(scope="session")
def hammer_ds(builtin_root):
    from pipeline.builtin import generate

    return generate("mw_hammer", builtin_root / "mw_hammer", episodes=2, seed=0, progress=False)
