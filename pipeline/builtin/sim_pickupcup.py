"""A tabletop close to RLBench PickUpCup: pick the red cup, ignore the distractor.

Scene (MJCF below): a table, a red target cup and a distractor cup of random
(non-red) colour at random, non-overlapping positions, and a parallel-jaw
gripper on a vertical arm link, driven by a mocap body (weld) and two
position-controlled fingers. Cups are open (bottom disc + ring of wall boxes)
and free to move.

`PickupCupEnv` is a gymnasium.Env: observation {"observation.image": (224,224,3)
u8, "observation.state": (4,) f32 = hand xyz + finger closure in [0,1]},
action (4,) in [-1,1] = (dx, dy, dz) hand velocity (x ACTION_SCALE m per step)
+ grip (-1 open .. 1 closed); reward 1 on success else 0; terminated on success
(red cup bottom lifted > LIFT_SUCCESS above its start while held); truncated
after MAX_STEPS. `expert_action()` is the scripted expert (privileged state).

Dataset: episode i uses reset(seed=hash(seed, i)); only successful episodes are
kept; frames are lossless PNG (LeRobot image features); the GT sidecar also holds
``object_state`` (F,6) f32, both cups' positions (the oracle policy's input); fps 50 (10 x 2 ms physics steps per control step). GT ids (furniture is
background): 0 background (floor, table), 1 target_cup, 2 distractor_cup, 3 gripper
(fingers, palm and arm link).
"""

from __future__ import annotations

import colorsys
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from pipeline.builtin import writer
from pipeline.builtin.render import FreeCamera, MaskedRenderer, geom_gt_ids

NAME = "sim_pickupcup"
HEIGHT = WIDTH = 224
FRAME_SKIP = 10
TIMESTEP = 0.002
FPS = round(1 / (FRAME_SKIP * TIMESTEP))
ACTION_SCALE = 0.015
MAX_STEPS = 150
LIFT_SUCCESS = 0.05
CUP_R, CUP_H, WALL_T = 0.035, 0.09, 0.006
FINGER_TRAVEL = 0.05
HAND_START = np.array([0.0, -0.12, 0.3])
TASK = "pick up the red cup"
RED = (0.85, 0.08, 0.08)
GT_NAMES = {1: "target_cup", 2: "distractor_cup", 3: "gripper"}
BODY_IDS = {"target_cup": 1, "distractor_cup": 2, "hand": 3}  # the table is furniture: background 0
CAMERA = FreeCamera(lookat=(0.0, 0.06, 0.08), distance=0.62, azimuth=90.0, elevation=-40.0)
STATE_NAMES = ("hand_x", "hand_y", "hand_z", "grip_closed")
ACTION_NAMES = ("dx", "dy", "dz", "grip")
DEFAULTS = {"episodes": 100, "seed": 0}


def _cup(name: str) -> str:
    n_walls = 12
    seg = np.pi * CUP_R / n_walls * 1.08  # half-length: neighbouring wall boxes overlap
    walls = "\n".join(
        f'      <geom type="box" size="{WALL_T / 2:.4f} {seg:.4f} {CUP_H / 2:.4f}" '
        f'pos="{(CUP_R - WALL_T / 2) * np.cos(a):.4f} {(CUP_R - WALL_T / 2) * np.sin(a):.4f} {CUP_H / 2:.4f}" '
        f'euler="0 0 {a:.4f}" material="{name}"/>'
        for a in np.linspace(0, 2 * np.pi, n_walls, endpoint=False)
    )
    return f"""    <body name="{name}" pos="0 0 0">
      <freejoint name="{name}_joint"/>
      <geom type="cylinder" size="{CUP_R:.4f} 0.004" pos="0 0 0.004" material="{name}" mass="0.03"/>
{walls}
    </body>"""


def _xml() -> str:
    return f"""<mujoco model="pickupcup">
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="5"/>
  <visual><global offwidth="{WIDTH}" offheight="{HEIGHT}" fovy="45"/><quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45"/></visual>
  <default>
    <geom friction="1.5 0.02 0.001" solref="0.005 1" condim="4" density="400"/>
  </default>
  <asset>
    <texture name="wood" type="2d" builtin="flat" width="64" height="64" rgb1="0.62 0.48 0.34" mark="random" markrgb="0.55 0.42 0.3" random="0.3"/>
    <material name="table" texture="wood" texrepeat="4 4"/>
    <texture name="floor" type="2d" builtin="checker" width="256" height="256" rgb1="0.3 0.32 0.35" rgb2="0.25 0.27 0.3"/>
    <material name="floor" texture="floor" texrepeat="10 10"/>
    <material name="target_cup" rgba="{RED[0]} {RED[1]} {RED[2]} 1"/>
    <material name="distractor_cup" rgba="0.1 0.4 0.9 1"/>
    <material name="metal" rgba="0.7 0.72 0.75 1" specular="0.5"/>
    <material name="dark" rgba="0.15 0.15 0.17 1"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.3 -0.4 1.2" dir="-0.25 0.35 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.05" material="floor"/>
    <body name="table" pos="0 0 0">
      <geom type="box" pos="0 0 -0.02" size="0.45 0.35 0.02" material="table"/>
      <geom type="box" pos="0.4 0.3 -0.4" size="0.025 0.025 0.36" material="dark"/>
      <geom type="box" pos="-0.4 0.3 -0.4" size="0.025 0.025 0.36" material="dark"/>
      <geom type="box" pos="0.4 -0.3 -0.4" size="0.025 0.025 0.36" material="dark"/>
      <geom type="box" pos="-0.4 -0.3 -0.4" size="0.025 0.025 0.36" material="dark"/>
    </body>
{_cup("target_cup")}
{_cup("distractor_cup")}
    <body name="mocap" mocap="true" pos="{HAND_START[0]} {HAND_START[1]} {HAND_START[2]}"/>
    <body name="hand" pos="{HAND_START[0]} {HAND_START[1]} {HAND_START[2]}" gravcomp="1">
      <freejoint name="hand_joint"/>
      <geom name="palm" type="box" size="0.07 0.02 0.012" pos="0 0 0.055" material="dark" mass="0.3"/>
      <geom name="arm" type="cylinder" size="0.02 0.25" pos="0 0 0.32" material="metal" mass="0.2"/>
      <geom name="wrist" type="cylinder" size="0.03 0.02" pos="0 0 0.085" material="dark" mass="0.1"/>
      <body name="finger_left" pos="-0.065 0 0" gravcomp="1">
        <joint name="left" type="slide" axis="1 0 0" range="0 {FINGER_TRAVEL}" damping="5"/>
        <geom type="box" size="0.006 0.018 0.045" pos="0 0 0.01" material="metal" mass="0.05"/>
      </body>
      <body name="finger_right" pos="0.065 0 0" gravcomp="1">
        <joint name="right" type="slide" axis="-1 0 0" range="0 {FINGER_TRAVEL}" damping="5"/>
        <geom type="box" size="0.006 0.018 0.045" pos="0 0 0.01" material="metal" mass="0.05"/>
      </body>
    </body>
  </worldbody>
  <equality>
    <weld body1="mocap" body2="hand" solref="0.01 1"/>
  </equality>
  <actuator>
    <position joint="left" kp="300" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-15 15"/>
    <position joint="right" kp="300" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-15 15"/>
  </actuator>
</mujoco>"""


class PickupCupEnv(gym.Env):
    """Gymnasium env of the task; renders the dataset camera (and GT masks when asked)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, max_steps: int = MAX_STEPS):
        self.model = mujoco.MjModel.from_xml_string(_xml())
        self.data = mujoco.MjData(self.model)
        self.renderer = MaskedRenderer(self.model, HEIGHT, WIDTH, geom_gt_ids(self.model, BODY_IDS))
        self.camera = CAMERA  # what observations render from (eval-bc's camera shift moves it)
        self.max_steps = max_steps
        self.render_mode = "rgb_array"
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                "observation.image": gym.spaces.Box(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8),
                "observation.state": gym.spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32),
            }
        )
        m = self.model
        self._cup_qpos = {
            n: m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{n}_joint")]
            for n in ("target_cup", "distractor_cup")
        }
        self._hand_qpos = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hand_joint")]
        self._distractor_mat = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "distractor_cup")
        self._t = 0
        self._phase = 0
        self._grip_timer = 0
        self._cup_z0 = 0.0
        self._last_rgb = np.zeros((HEIGHT, WIDTH, 3), np.uint8)

    # -- state ------------------------------------------------------------------
    def hand_pos(self) -> np.ndarray:
        return self.data.body("hand").xpos.copy()

    def cup_pos(self, name: str = "target_cup") -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def grip_closed(self) -> float:
        return float(self.data.joint("left").qpos[0] + self.data.joint("right").qpos[0]) / (2 * FINGER_TRAVEL)

    def object_state(self) -> np.ndarray:
        """Privileged object state: target cup xyz + distractor cup xyz (the oracle policy's input)."""
        return np.concatenate([self.cup_pos("target_cup"), self.cup_pos("distractor_cup")]).astype(np.float32)

    def _state(self) -> np.ndarray:
        return np.array([*self.hand_pos(), self.grip_closed()], dtype=np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        self._last_rgb, _ = self.renderer.render(self.data, self.camera, with_mask=False)
        return {"observation.image": self._last_rgb, "observation.state": self._state()}

    def success(self) -> bool:
        return bool(self.cup_pos()[2] > self._cup_z0 + LIFT_SUCCESS and self.grip_closed() > 0.2)

    # -- gym API ----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        target = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.17)])
        while True:
            other = np.array([rng.uniform(-0.22, 0.22), rng.uniform(-0.05, 0.17)])
            if np.linalg.norm(other - target) > 0.16:
                break
        for name, xy in (("target_cup", target), ("distractor_cup", other)):
            a = self._cup_qpos[name]
            yaw = rng.uniform(0, np.pi)
            d.qpos[a : a + 7] = (*xy, 0.0, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        hue = (rng.uniform(0.12, 0.88)) % 1.0  # away from red
        m.mat_rgba[self._distractor_mat] = (
            *colorsys.hsv_to_rgb(hue, rng.uniform(0.5, 1), rng.uniform(0.5, 1)),
            1,
        )
        start = HAND_START + rng.uniform(-0.03, 0.03, 3)
        d.qpos[self._hand_qpos : self._hand_qpos + 3] = start
        d.mocap_pos[0] = start
        mujoco.mj_forward(m, d)
        for _ in range(50):  # let the cups settle on the table
            mujoco.mj_step(m, d)
        self._cup_z0 = float(self.cup_pos()[2])
        self._t, self._phase, self._grip_timer = 0, 0, 0
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1, 1)
        d = self.data
        d.mocap_pos[0] = np.clip(d.mocap_pos[0] + a[:3] * ACTION_SCALE, [-0.4, -0.3, 0.0], [0.4, 0.3, 0.45])
        d.ctrl[:] = (a[3] + 1) / 2 * FINGER_TRAVEL
        for _ in range(FRAME_SKIP):
            mujoco.mj_step(self.model, d)
        self._t += 1
        ok = self.success()
        return self._obs(), float(ok), ok, self._t >= self.max_steps, {"is_success": ok, "success": ok}

    def render(self) -> np.ndarray:
        return self._last_rgb

    def render_with_mask(self) -> tuple[np.ndarray, np.ndarray]:
        rgb, mask = self.renderer.render(self.data, self.camera)
        assert mask is not None
        return rgb, mask

    def close(self) -> None:
        self.renderer.close()

    # -- scripted expert ---------------------------------------------------------
    def expert_action(self) -> np.ndarray:
        """Above the red cup -> down around its wall -> close -> lift (closed loop on true state)."""
        hand, cup = self.hand_pos(), self.cup_pos()
        grasp_z = cup[2] + 0.05
        above_z = cup[2] + CUP_H + 0.09
        grip = -1.0
        if self._phase == 0:  # over the cup at a safe height
            goal = np.array([cup[0], cup[1], max(above_z, min(hand[2], above_z + 0.05))])
            if np.linalg.norm(hand[:2] - cup[:2]) < 0.008:
                self._phase = 1
        if self._phase == 1:  # straight down
            goal = np.array([cup[0], cup[1], grasp_z])
            if hand[2] < grasp_z + 0.006:
                self._phase = 2
        if self._phase == 2:  # close
            goal, grip = np.array([cup[0], cup[1], grasp_z]), 1.0
            self._grip_timer += 1
            if self._grip_timer > 6:
                self._phase = 3
        if self._phase == 3:  # lift
            goal, grip = np.array([hand[0], hand[1], self._cup_z0 + 0.05 + 0.15]), 1.0
        delta = np.clip((goal - hand) / ACTION_SCALE, -1, 1)
        return np.array([*delta, grip], dtype=np.float32)


def rollout(env: PickupCupEnv, seed: int, episode: int) -> writer.Item:
    env.reset(seed=int(np.random.SeedSequence((seed, episode)).generate_state(1)[0]))
    images, masks, actions, states, objs = [], [], [], [], []
    for _ in range(env.max_steps):
        rgb, mask = env.render_with_mask()
        action = env.expert_action()
        images.append(rgb)
        masks.append(mask)
        actions.append(action)
        states.append(env._state())
        objs.append(env.object_state())
        _, _, terminated, truncated, _ = env.step(action)
        if terminated:
            return writer.Item(
                np.stack(images),
                np.stack(masks),
                np.stack(actions),
                np.stack(states),
                TASK,
                extra={"object_state": np.stack(objs)},
            )
        if truncated:
            break
    return writer.Item.failed()


def spec(options: dict[str, Any]) -> writer.Spec:
    return writer.Spec(
        generator=NAME,
        repo_id=f"soft/{NAME}",
        fps=FPS,
        height=HEIGHT,
        width=WIDTH,
        action_names=ACTION_NAMES,
        state_names=STATE_NAMES,
        gt_names=GT_NAMES,
        options=options,
        robot_type="mocap_gripper",
        gt_attrs={"object_state": "target cup xyz + distractor cup xyz per frame, metres"},
    )


def generate(
    root: Path, *, seed: int = 0, episodes: int = 100, progress: bool = True, force: bool = False
) -> Path:
    env: PickupCupEnv | None = None

    def make_item(i: int) -> writer.Item:
        nonlocal env
        env = env or PickupCupEnv()
        return rollout(env, seed, i)

    try:
        return writer.build(
            root,
            spec({"episodes": int(episodes), "seed": int(seed)}),
            make_item,
            int(episodes),
            max_attempts=2 * int(episodes) + 10,
            progress=progress,
            force=force,
        )
    finally:
        if env is not None:
            env.close()


def make_env(seed: int = 0) -> PickupCupEnv:
    """Gymnasium env for rollouts; call reset(seed=...) to draw a scene."""
    env = PickupCupEnv()
    env.reset(seed=seed)
    return env
