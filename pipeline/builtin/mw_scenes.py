"""Any Meta-World v3 task, seen from a look-at camera of your choice: scenes for validating
object discovery away from the scenes its defaults were tuned on.

Each episode i runs the task's scripted expert (``metaworld.policies.Sawyer<Task>V3Policy``)
from Meta-World's own random reset (seeded by ``(seed, i)``) and keeps the episode when
it succeeds, as mw_hammer does. Options: ``task`` (e.g. ``pick-place-v3``; several,
comma-separated, make one dataset that mixes scenes, episode i of task i mod n), the camera's
``azimuth`` and ``elevation`` in degrees and ``distance`` in metres (looking at the
table centre), ``episodes``, ``seed``.

GT ids follow the built-in convention (furniture is background): 0 background (floor,
sky, table top and its retaining walls), 1 gripper (the ``right_hand`` subtree), 2 robot
arm (the rest of the ``base`` tree), then one id per other top-level body of the task
(its objects: a puck, a drawer, a button box, ...) in model order, numbered on across the
tasks of a mixed dataset so that an id names one object. The mocap body has no geometry.
``gt_names`` in the GT store name each id.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pipeline.builtin import mw_hammer, writer
from pipeline.builtin.errors import BuiltinError
from pipeline.builtin.render import FreeCamera, MaskedRenderer, geom_gt_ids

NAME = "mw_scenes"
FURNITURE = ("tablelink", "RetainingWall", "mocap")
LOOKAT = (0.0, 0.65, 0.05)
DEFAULTS = {
    "task": "pick-place-v3",
    "azimuth": 45,
    "elevation": -40,
    "distance": 1.5,
    "episodes": 3,
    "seed": 0,
}


def policy_for(task: str) -> Any:
    """The scripted expert of a Meta-World task name (``drawer-open-v3`` -> SawyerDrawerOpenV3Policy)."""
    import metaworld.policies as policies

    stem = task.removesuffix("-v3")
    name = "Sawyer" + "".join(w.capitalize() for w in stem.split("-")) + "V3Policy"
    if not hasattr(policies, name):
        known = sorted(n for n in dir(policies) if n.startswith("Sawyer") and n.endswith("V3Policy"))
        raise BuiltinError(f"{NAME}: no expert policy {name} for task {task!r}; Meta-World has {len(known)}")
    return getattr(policies, name)()


def gt_assignment(model: mujoco.MjModel, next_id: int = 3) -> tuple[dict[str, int], dict[int, str]]:
    """Body name -> GT id and GT id -> name, by the convention in the module doc; the task's
    objects are numbered from `next_id`."""
    assign, names = {"right_hand": 1, "base": 2}, {1: "gripper", 2: "robot_arm"}
    for b in range(1, model.nbody):
        if model.body_parentid[b] != 0:
            continue
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b)
        if name in assign or name in FURNITURE:
            continue
        assign[name], names[next_id] = next_id, name
        next_id += 1
    return assign, names


def task_list(task: str) -> list[str]:
    """The tasks of a `task` option: one name or several, comma-separated."""
    tasks = [t.strip() for t in str(task).split(",") if t.strip()]
    if not tasks:
        raise BuiltinError(f"{NAME}: task is empty; name a Meta-World v3 task, e.g. {DEFAULTS['task']}")
    return tasks


class Simulator:
    def __init__(self, task: str, camera: FreeCamera, first_id: int = 3) -> None:
        import metaworld

        bench = metaworld.MT1(task, seed=0)
        self.env = bench.train_classes[task]()
        self.env.set_task(bench.train_tasks[0])
        assign, self.gt_names = gt_assignment(self.env.model, first_id)
        self.renderer = MaskedRenderer(
            self.env.model, mw_hammer.HEIGHT, mw_hammer.WIDTH, geom_gt_ids(self.env.model, assign)
        )
        self.camera = camera

    def close(self) -> None:
        self.renderer.close()
        self.env.close()


def rollout(sim: Simulator, task: str, seed: int, episode: int) -> writer.Item:
    policy = policy_for(task)
    rng = mw_hammer.episode_rng(seed, episode)
    space = sim.env._random_reset_space
    sim.env._last_rand_vec = rng.uniform(space.low, space.high)
    sim.env._freeze_rand_vec = True
    obs, _ = sim.env.reset()
    images, masks, actions, states = [], [], [], []
    for _ in range(mw_hammer.MAX_STEPS * 2):
        rgb, mask = sim.renderer.render(sim.env.data, sim.camera)
        action = np.clip(policy.get_action(obs), -1, 1).astype(np.float32)
        images.append(rgb)
        masks.append(mask)
        actions.append(action)
        states.append(obs[:4].astype(np.float32))
        obs, _, _, truncated, info = sim.env.step(action)
        if info["success"]:
            return writer.Item(np.stack(images), np.stack(masks), np.stack(actions), np.stack(states), task)
        if truncated:
            break
    return writer.Item.failed()


def generate(
    root: Path,
    *,
    task: str = DEFAULTS["task"],
    azimuth: float = DEFAULTS["azimuth"],
    elevation: float = DEFAULTS["elevation"],
    distance: float = DEFAULTS["distance"],
    episodes: int = DEFAULTS["episodes"],
    seed: int = DEFAULTS["seed"],
    progress: bool = True,
    force: bool = False,
) -> Path:
    """Write `episodes` successful expert demonstrations of `task` to `root` (resumable)."""
    camera = FreeCamera(
        lookat=LOOKAT, distance=float(distance), azimuth=float(azimuth), elevation=float(elevation)
    )
    options = {
        "task": str(task),
        "azimuth": float(azimuth),
        "elevation": float(elevation),
        "distance": float(distance),
        "episodes": int(episodes),
        "seed": int(seed),
    }
    tasks = task_list(str(task))
    for t in tasks:
        policy_for(t)  # an unknown task fails before any rendering
    sims: list[Simulator] = []
    try:
        for t in tasks:
            first = max((i for s in sims for i in s.gt_names), default=2) + 1
            sims.append(Simulator(t, camera, first))
        gt_names = {i: n for s in sims for i, n in s.gt_names.items()}
        spec = writer.Spec(
            generator=NAME,
            repo_id=f"soft/{NAME}",
            fps=mw_hammer.FPS,
            height=mw_hammer.HEIGHT,
            width=mw_hammer.WIDTH,
            action_names=mw_hammer.ACTION_NAMES,
            state_names=mw_hammer.STATE_NAMES,
            gt_names=gt_names,
            options=options,
            robot_type="sawyer",
        )
        return writer.build(
            root,
            spec,
            lambda i: rollout(sims[i % len(sims)], tasks[i % len(sims)], int(seed), i),
            int(episodes),
            max_attempts=2 * int(episodes) + 10,
            progress=progress,
            force=force,
        )
    finally:
        for sim in sims:
            sim.close()
