"""Built-in dataset tests; the generated datasets (builtin_root, hammer_ds) live in tests/conftest.py."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
