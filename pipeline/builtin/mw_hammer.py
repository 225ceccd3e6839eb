"""Meta-World hammer-v3 demonstrations by the scripted SawyerHammerV3Policy expert.

Each episode i draws the hammer's start position from ``np.random.default_rng((seed, i))``
inside Meta-World's own reset range, runs the expert until the nail is in
(Meta-World's success flag) or MAX_STEPS, and keeps only successful episodes
(the attempt count and rate are in ``soft_builtin.json``). The episode ends on
the first successful step.

Camera: a look-at camera added here (not one of Meta-World's, whose corner views
render upside down) that frames hammer, nail box and gripper; upright, 224x224.

Frames: ``observation.image`` (224,224,3) lossless PNG (LeRobot image feature); ``observation.state`` (4,) =
hand xyz + gripper opening (Meta-World obs[0:4]); ``action`` (4,) = the expert's
action (dx, dy, dz mocap delta in [-1,1], gripper effort); fps 80 (Meta-World's
control period is 5 x 2.5 ms).

GT ids (sidecar zarr ``masks``), by the built-in convention that scene furniture is
background: 0 background (floor, sky, table top and its retaining walls), 1 hammer,
2 nail box (box + nail), 3 gripper (wrist link, fingers, pads), 4 robot arm
(pedestal, links, head). The store also holds
``hammer_pos`` (F,3) f32, the hammer body's world position per frame,
``object_state`` (F,14) f32, Meta-World's object observation (hammer xyz + quaternion,
nail xyz + quaternion, obs[4:18]; the oracle policy's input in eval-bc), and attrs
``camera`` (lookat/distance/azimuth/elevation/fovy) to project it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from pipeline.builtin import writer
from pipeline.builtin.render import FreeCamera, MaskedRenderer, geom_gt_ids

NAME = "mw_hammer"
ENV_NAME = "hammer-v3"
HEIGHT = WIDTH = 224
FPS = 80
MAX_STEPS = 200
TASK = "pick up the hammer and drive the nail into the box"
CAMERA = FreeCamera(lookat=(0.1, 0.62, 0.08), distance=0.8, azimuth=140.0, elevation=-40.0)
GT_NAMES = {1: "hammer", 2: "nail_box", 3: "gripper", 4: "robot_arm"}
# nearest named ancestor body -> GT id (the gripper subtree overrides the arm's root body "base")
# The table (tablelink, RetainingWall) is furniture: under no listed body, so background 0.
BODY_IDS = {"hammerbody": 1, "box": 2, "right_hand": 3, "base": 4}
STATE_NAMES = ("hand_x", "hand_y", "hand_z", "gripper_open")
ACTION_NAMES = ("dx", "dy", "dz", "grip")
DEFAULTS = {"episodes": 10, "seed": 0}


def _metaworld_env() -> Any:
    """The raw SawyerHammerEnvV3 with a task set (fully observable, position given per reset)."""
    import metaworld

    bench = metaworld.MT1(ENV_NAME, seed=0)
    env = bench.train_classes[ENV_NAME]()
    env.set_task(bench.train_tasks[0])
    return env


def _set_hammer_start(env: Any, rng: np.random.Generator) -> None:
    space = env._random_reset_space  # Meta-World's own reset range for this task
    env._last_rand_vec = rng.uniform(space.low, space.high)
    env._freeze_rand_vec = True


def object_state(obs: np.ndarray) -> np.ndarray:
    """The privileged object state (hammer and nail pose) from a Meta-World observation."""
    return np.asarray(obs[4:18], np.float32)


def episode_rng(seed: int, episode: int) -> np.random.Generator:
    return np.random.default_rng((seed, episode))


class Simulator:
    """Meta-World env + masked renderer; reused across episodes (a GL context is costly)."""

    def __init__(self) -> None:
        self.env = _metaworld_env()
        self.renderer = MaskedRenderer(self.env.model, HEIGHT, WIDTH, geom_gt_ids(self.env.model, BODY_IDS))
        self.renderer.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = True
        self.fovy = float(self.env.model.vis.global_.fovy)
        self.camera = CAMERA  # what observe renders from (eval-bc's camera shift moves it)

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        _set_hammer_start(self.env, rng)
        obs, _ = self.env.reset()
        return obs

    def observe(self, with_mask: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        return self.renderer.render(self.env.data, self.camera, with_mask=with_mask)

    def hammer_pos(self) -> np.ndarray:
        return self.env.data.body("hammer").xpos.astype(np.float32).copy()

    def close(self) -> None:
        self.renderer.close()
        self.env.close()


def rollout(sim: Simulator, seed: int, episode: int) -> writer.Item:
    """One expert episode; frame t is the observation before action t."""
    from metaworld.policies import SawyerHammerV3Policy

    policy = SawyerHammerV3Policy()
    obs = sim.reset(episode_rng(seed, episode))
    images, masks, actions, states, hpos, objs = [], [], [], [], [], []
    for _ in range(MAX_STEPS):
        rgb, mask = sim.observe()
        action = np.clip(policy.get_action(obs), -1, 1).astype(np.float32)
        images.append(rgb)
        masks.append(mask)
        actions.append(action)
        states.append(obs[:4].astype(np.float32))
        hpos.append(sim.hammer_pos())
        objs.append(object_state(obs))
        obs, _, _, truncated, info = sim.env.step(action)
        if info["success"]:
            return writer.Item(
                images=np.stack(images),
                masks=np.stack(masks),
                actions=np.stack(actions),
                states=np.stack(states),
                task=TASK,
                extra={"hammer_pos": np.stack(hpos), "object_state": np.stack(objs)},
            )
        if truncated:
            break
    return writer.Item.failed()


def spec(options: dict[str, Any], generator: str = NAME) -> writer.Spec:
    return writer.Spec(
        generator=generator,
        repo_id=f"soft/{generator}",
        fps=FPS,
        height=HEIGHT,
        width=WIDTH,
        action_names=ACTION_NAMES,
        state_names=STATE_NAMES,
        gt_names=GT_NAMES,
        options=options,
        robot_type="sawyer",
        gt_attrs={
            "camera": {
                "lookat": list(CAMERA.lookat),
                "distance": CAMERA.distance,
                "azimuth": CAMERA.azimuth,
                "elevation": CAMERA.elevation,
                "fovy": 45.0,
            },
            "hammer_pos": "hammer body world position (x,y,z) per frame, metres",
            "object_state": "Meta-World obs[4:18]: hammer xyz + quaternion, nail xyz + quaternion",
        },
    )


def generate(
    root: Path, *, seed: int = 0, episodes: int = 10, progress: bool = True, force: bool = False
) -> Path:
    """Write `episodes` successful expert demonstrations to `root` (resumable; see writer)."""
    options = {"episodes": int(episodes), "seed": int(seed)}
    sim: Simulator | None = None

    def make_item(i: int) -> writer.Item:
        nonlocal sim
        sim = sim or Simulator()
        return rollout(sim, seed, i)

    try:
        return writer.build(
            root,
            spec(options),
            make_item,
            int(episodes),
            max_attempts=2 * int(episodes) + 10,
            progress=progress,
            force=force,
        )
    finally:
        if sim is not None:
            sim.close()


class HammerImageEnv(gym.Env):
    """hammer-v3 with the dataset's observation: {"observation.image": (224,224,3) u8 from the
    dataset camera, "observation.state": (4,) f32}; action (4,) in [-1,1]; terminated on success;
    truncated after MAX_STEPS. reset(seed=s) draws the hammer position like episode 0 of seed s."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, seed: int = 0, max_steps: int = MAX_STEPS):
        self.sim = Simulator()
        self.max_steps = max_steps
        self._seed = seed
        self._episode = 0
        self._t = 0
        self.render_mode = "rgb_array"
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                "observation.image": gym.spaces.Box(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8),
                "observation.state": gym.spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32),
            }
        )
        self._last_obs: np.ndarray | None = None

    def _obs(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        rgb, _ = self.sim.observe(with_mask=False)
        self._last_rgb = rgb
        return {"observation.image": rgb, "observation.state": raw[:4].astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed, self._episode = seed, 0
        raw = self.sim.reset(episode_rng(self._seed, self._episode))
        self._episode += 1
        self._t = 0
        self._raw = raw
        return self._obs(raw), {"raw_obs": raw}

    def step(self, action):
        raw, reward, _, _, info = self.sim.env.step(np.clip(np.asarray(action, dtype=np.float32), -1, 1))
        self._t += 1
        self._raw = raw
        success = bool(info["success"])
        info = {**info, "is_success": success, "raw_obs": raw}
        return self._obs(raw), float(reward), success, self._t >= self.max_steps, info

    def render(self) -> np.ndarray:
        return self._last_rgb

    def object_state(self) -> np.ndarray:
        """The privileged object state of the current step (what the dataset stores as object_state)."""
        return object_state(self._raw)

    def close(self) -> None:
        self.sim.close()


def make_env(seed: int = 0) -> HammerImageEnv:
    """Gymnasium env for rolling out policies trained on this dataset (same camera and state)."""
    return HammerImageEnv(seed=seed)
