"""Shared pytest setup: make tests/fixtures_data.py importable as `fixtures_data` from every test directory.

pytest puts this file's directory (tests/) on sys.path; tests/pipeline/ and tests/stages/ (directories
without __init__.py) would then shadow the real packages as namespace packages, because the editable
install's finder comes after sys.path. The repository root goes first on sys.path so `pipeline`,
`stages` and `schemas` resolve to the real packages.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
_ROOT = str(Path(__file__).resolve().parent.parent)
if sys.path[:1] != [_ROOT]:
    sys.path.insert(0, _ROOT)

if "fixtures_data" not in sys.modules:
    _spec = importlib.util.spec_from_file_location(
        "fixtures_data", Path(__file__).with_name("fixtures_data.py")
    )
    _module = importlib.util.module_from_spec(_spec)
    sys.modules["fixtures_data"] = _module
    _spec.loader.exec_module(_module)


# Small real datasets, generated once per test session (real MuJoCo renders, lerobot's writer).
@pytest.fixture(scope="session")
def builtin_root(tmp_path_factory):
    return tmp_path_factory.mktemp("builtin")


@pytest.fixture(scope="session")
def hammer_ds(builtin_root):
    from pipeline.builtin import generate

    return generate("mw_hammer", builtin_root / "mw_hammer", episodes=2, seed=0, progress=False)
