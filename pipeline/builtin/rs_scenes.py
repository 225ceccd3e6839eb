"""robosuite tabletop tasks with one Panda arm or two: validation scenes for object discovery whose
scenes, robot and assets this project did not write (robosuite 1.5, on MuJoCo).

Why: the other built-ins are Meta-World's Sawyer or scenes made here; robosuite's tasks have
another arm (Panda), other grippers, materials and cameras, and an independent ground truth
taken from MuJoCo's own segmentation, so discovery is checked away from what it was tuned on.

Tasks (option ``task``): ``Lift`` (one cube), ``Stack`` (two cubes), ``PickPlaceCan`` (a can and
the two bins), ``NutAssemblySquare`` (the square nut and both pegs), ``Door`` (a hinged door).
Each episode i resets the task from robosuite's own randomisation, seeded by ``(seed, i)``,
and runs a scripted OSC_POSE controller for ``frames`` control steps (20 Hz): move above the
task's grasp point (the cube, the can, the nut's handle, the door handle), descend, close
the gripper, then lift (or pull, for the door). It need not succeed; every episode is kept.

Two-arm tasks (issue 22, failure 4: look-alike instances): ``TwoArmLift`` (a pot with two
handles) and ``TwoArmPegInHole`` (a peg held by the first hand, a plate with a hole by the
second; robosuite gives these arms no gripper). Two identical Pandas face each other across
the scene (robosuite's ``env_configuration="opposed"``). Each arm runs the single-arm script
towards its own goal (TwoArmLift: its pot handle; TwoArmPegInHole: a point beside its hand
towards the other hand) on its own clock (the second arm starts `TWO_ARM_DELAY` of the episode
later), plus a sway of its own amplitude, axis and period (`SWAY`), so the two move
independently. OSC_POSE deltas are commanded in each robot's base frame, which the opposed
arms have rotated by ±90°; the script rotates its world-frame deltas into it.

Frames are rendered here with ``mujoco.Renderer`` from one of robosuite's model cameras
(option ``camera``; ``default`` is the task's own: ``agentview``, ``sideview`` for Door,
``frontview`` for the two-arm tasks),
224x224 by default (option ``size``, the square frame's side: the resolution study renders
448), with robosuite's own visibility rules (visual geoms only: collision geoms, sites
and the mocap target markers are hidden). That
renderer returns upright images (row 0 is the top of the picture), unlike robosuite's
offscreen observations, which follow the OpenGL convention and come out vertically flipped;
RGB and mask come from the same scene update, so they align pixel for pixel.

GT ids (sidecar zarr ``masks``), by the built-in convention that scene furniture is
background: 0 background (floor, walls, table, the bins, the robot's pedestal/mount),
1 gripper (every body of the Panda gripper: hand, fingers, pads), 2 robot arm (the Panda
links ``robot0_*``), then 3.. the task's objects in the order of ``TASKS[task].objects``
(e.g. Stack: 3 cubeA, 4 cubeB; NutAssemblySquare: 3 square_nut, 4 square_peg, 5 round_peg).
Two-arm tasks number the parts per robot, then the objects: TwoArmLift 1 gripper0, 2 robot_arm0,
3 gripper1, 4 robot_arm1, 5 pot; TwoArmPegInHole (no grippers) 1 robot_arm0, 2 robot_arm1,
3 peg, 4 hole. Both pedestals are background.
Objects robosuite moves out of the scene (the other PickPlace items and nut) and its
ghost target markers in the PickPlace bin are background. ``gt_names`` in the GT store name
each id. The store also holds per frame ``object_pos`` (F,K,3) the world position of each
object's root body (the object ids in order), ``camera_pos`` (F,3), ``camera_xmat`` (F,3,3) and
``camera_fovy`` (F,) the camera's pose and field of view (MuJoCo convention: it looks along
-z, +y is up in the image; `project` maps world points to pixels with them), and
``object_state`` robosuite's ``object-state`` observation; attrs ``camera`` name the camera.
Two-arm tasks add ``hand_pos`` (F,2,3): each robot's hand (end-effector) position.

Frames: ``observation.image`` (224,224,3); ``observation.state`` (9,) = eef xyz, eef quaternion
(x,y,z,w) and the two finger joint positions; ``action`` (7,) = the OSC_POSE delta (dx, dy, dz,
dax, day, daz in [-1,1]) and the gripper command (-1 open, 1 close). Two arms: both robots' in
turn, each name prefixed ``robot0_`` / ``robot1_`` (TwoArmLift: state (18,), action (14,) in each
robot's base frame; TwoArmPegInHole, without fingers and grip: state (14,), action (12,)).
"""

from __future__ import annotations

import importlib.metadata
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pipeline.builtin import mw_hammer, writer
from pipeline.builtin.errors import BuiltinError
from pipeline.builtin.render import MaskedRenderer, geom_gt_ids

NAME = "rs_scenes"
HEIGHT, WIDTH = mw_hammer.HEIGHT, mw_hammer.WIDTH
CONTROL_FREQ = 20  # robosuite's default control rate; one frame per control step
ROBOT = "Panda"
GRIPPER_ID, ARM_ID, FIRST_OBJECT_ID = 1, 2, 3
STATE_NAMES = (
    "eef_x",
    "eef_y",
    "eef_z",
    "eef_qx",
    "eef_qy",
    "eef_qz",
    "eef_qw",
    "finger_left",
    "finger_right",
)
ACTION_NAMES = ("dx", "dy", "dz", "dax", "day", "daz", "grip")
VISUAL_GEOM_GROUP = 1  # robosuite: group 0 collision geoms, 1 visual geoms, 2 the mocap target markers
DEFAULTS = {"task": "Lift", "camera": "default", "frames": 40, "episodes": 3, "seed": 0, "size": HEIGHT}


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class TwoArmSpec:
    """How the two arms of a two-arm task are placed and driven (one entry per arm)."""

    configuration: str  # robosuite's env_configuration: "opposed" (facing each other) or "parallel"
    grippers: bool  # False: robosuite's null gripper (the hands hold the task's objects)
    reach: tuple[str, str]  # the site each arm reaches for; "" = its own hand at reset
    offset: tuple[Vec3, Vec3]  # added to that point: the goal
    after: tuple[Vec3, Vec3]  # each hand's displacement once its gripper is closed


@dataclass(frozen=True)
class TaskSpec:
    """How a robosuite task is labelled and driven."""

    text: str  # the LeRobot task string
    # (GT name, robosuite root body): ids after the robots' in this order
    objects: tuple[tuple[str, str], ...]
    grasp: str  # the site the controller reaches for; "" = the first object's root body
    after: Vec3 = (0.0, 0.0, 0.2)  # eef displacement once the gripper is closed
    camera: str = "agentview"  # the camera of camera="default"
    two_arm: TwoArmSpec | None = None  # two Pandas instead of one


TASKS: dict[str, TaskSpec] = {
    "Lift": TaskSpec("lift the cube", (("cube", "cube_main"),), ""),
    "Stack": TaskSpec(
        "stack the red cube on the green cube", (("cubeA", "cubeA_main"), ("cubeB", "cubeB_main")), ""
    ),
    "PickPlaceCan": TaskSpec(
        "pick up the can and place it in its bin", (("can", "Can_main"),), "", (0.05, 0.1, 0.2)
    ),
    "NutAssemblySquare": TaskSpec(
        "put the square nut on the square peg",
        (("square_nut", "SquareNut_main"), ("square_peg", "peg1"), ("round_peg", "peg2")),
        "SquareNut_handle_site",
    ),
    "Door": TaskSpec(
        "open the door", (("door", "Door_main"),), "Door_handle", (-0.15, 0.0, -0.05), camera="sideview"
    ),
    # Robot 0 stands on the -y side, robot 1 on +y, both facing the scene's centre.
    "TwoArmLift": TaskSpec(
        "lift the pot by its two handles with both arms",
        (("pot", "pot_root"),),
        "",
        camera="frontview",  # agentview frames the pot only: the arms are cut off
        two_arm=TwoArmSpec(
            "opposed", True, ("pot_handle0", "pot_handle1"), ((0.0,) * 3, (0.0,) * 3), ((0.0, 0.0, 0.2),) * 2
        ),
    ),
    "TwoArmPegInHole": TaskSpec(
        "put the peg in the hole",
        (("peg", "peg_main"), ("hole", "hole_main")),
        "",
        camera="frontview",  # agentview cuts the first arm off at the picture's edge
        two_arm=TwoArmSpec(
            "opposed",
            False,
            ("", ""),
            # the peg's hand towards the hole, the hole's hand to meet it
            ((0.04, 0.1, -0.08), (-0.04, -0.06, -0.02)),
            ((0.0, 0.06, 0.08), (-0.06, 0.0, 0.1)),
        ),
    ),
}
MODEL_SEED = 0  # the global NumPy seed while robosuite builds a two-arm task's model
TWO_ARM_DELAY = (0.0, 0.3)  # when each arm's script starts, as a fraction of the episode
# each arm's sway, added to its script's target: (amplitude m, world axis, period in control steps)
SWAY: tuple[tuple[float, int, float], ...] = ((0.04, 0, 24.0), (0.05, 2, 40.0))


def task_spec(task: str) -> TaskSpec:
    if task not in TASKS:
        raise BuiltinError(f"{NAME}: unknown task {task!r}; known: {', '.join(sorted(TASKS))}")
    return TASKS[task]


def resolve_camera(task: str, camera: str) -> str:
    """The robosuite camera name; "default" is the task's own (agentview; sideview for Door,
    frontview for the two-arm tasks)."""
    return task_spec(task).camera if camera == "default" else camera


def n_robots(task: str) -> int:
    return 1 if task_spec(task).two_arm is None else 2


def part_ids(task: str) -> list[tuple[int | None, int]]:
    """(gripper id or None, arm id) of each robot: 1 gripper, 2 arm for one robot; per robot in
    turn for two (gripper0, arm0, gripper1, arm1; the arms alone without grippers)."""
    two = task_spec(task).two_arm
    if two is None:
        return [(GRIPPER_ID, ARM_ID)]
    if two.grippers:
        return [(1, 2), (3, 4)]
    return [(None, 1), (None, 2)]


def first_object_id(task: str) -> int:
    return max(max(g or 0, a) for g, a in part_ids(task)) + 1


def gt_names(task: str) -> dict[int, str]:
    if task_spec(task).two_arm is None:
        names = {GRIPPER_ID: "gripper", ARM_ID: "robot_arm"}
    else:
        names = {}
        for r, (gripper, arm) in enumerate(part_ids(task)):
            if gripper is not None:
                names[gripper] = f"gripper{r}"
            names[arm] = f"robot_arm{r}"
    first = first_object_id(task)
    for k, (name, _) in enumerate(task_spec(task).objects):
        names[first + k] = name
    return names


def state_names(task: str) -> tuple[str, ...]:
    two = task_spec(task).two_arm
    if two is None:
        return STATE_NAMES
    per_robot = STATE_NAMES if two.grippers else STATE_NAMES[:7]
    return tuple(f"robot{r}_{n}" for r in range(2) for n in per_robot)


def action_names(task: str) -> tuple[str, ...]:
    two = task_spec(task).two_arm
    if two is None:
        return ACTION_NAMES
    per_robot = ACTION_NAMES if two.grippers else ACTION_NAMES[:6]
    return tuple(f"robot{r}_{n}" for r in range(2) for n in per_robot)


# What robosuite logs at import about optional extras this generator does not use.
_IMPORT_HINTS = ("private macro file", "setup_macros.py", "robosuite_models", "mink-based whole-body IK")


def _not_an_import_hint(record: logging.LogRecord) -> bool:
    return not any(hint in record.getMessage() for hint in _IMPORT_HINTS)


def _import_robosuite() -> Any:
    """robosuite without its setup hints at import and its INFO line per env; warnings stay."""
    logger = logging.getLogger("robosuite_logs")
    if _not_an_import_hint not in logger.filters:
        logger.addFilter(_not_an_import_hint)
    import robosuite

    logger.setLevel(logging.WARNING)
    return robosuite


def make_env(task: str) -> Any:
    """The robosuite env (no robosuite renderer: frames are rendered by `Renderer` here)."""
    robosuite = _import_robosuite()
    two = task_spec(task).two_arm
    kwargs: dict[str, Any] = dict(
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        use_object_obs=True,
        control_freq=CONTROL_FREQ,
        hard_reset=False,  # keep one compiled model: the renderer holds it
        ignore_done=True,
    )
    # robosuite draws some object sizes (Lift's cube, TwoArmPegInHole's peg radius) from the global
    # NumPy generator when it builds the model: seed it, so every process builds the same scene
    saved = np.random.get_state()
    np.random.seed(MODEL_SEED)
    try:
        if two is None:
            return robosuite.make(task, robots=ROBOT, **kwargs)
        return robosuite.make(task, robots=[ROBOT, ROBOT], env_configuration=two.configuration, **kwargs)
    finally:
        np.random.set_state(saved)


def body_names(model: mujoco.MjModel) -> list[str]:
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(model.nbody)]


def gt_assignment(model: mujoco.MjModel, env: Any, task: str) -> dict[str, int]:
    """Body name -> GT id. Robot and mount bodies are listed one by one (the mount hangs under
    the robot's base body); an object's root body covers its subtree (a peg held by a hand
    too); the rest is background. A null gripper (no visual geoms) counts as its arm."""
    assign: dict[str, int] = {}
    for robot, (gripper_id, arm_id) in zip(env.robots, part_ids(task), strict=True):
        arm_prefix = robot.robot_model.naming_prefix  # "robot0_"
        gripper_prefixes = tuple(g.naming_prefix for g in robot.gripper.values())  # ("gripper0_right_",)
        mount_prefix = robot.robot_model.base.naming_prefix  # "fixed_mount0_": pedestal, feet, controller box
        for name in body_names(model):
            if name.startswith(gripper_prefixes):
                assign[name] = arm_id if gripper_id is None else gripper_id
            elif name.startswith(mount_prefix):
                assign[name] = 0
            elif name.startswith(arm_prefix):
                assign[name] = arm_id
    known = set(body_names(model))
    first = first_object_id(task)
    for k, (_, body) in enumerate(task_spec(task).objects):
        if body not in known:
            raise BuiltinError(f"{NAME}: robosuite's {task} has no body {body!r} (robosuite version?)")
        assign[body] = first + k
    return assign


class Renderer(MaskedRenderer):
    """RGB + GT mask of a named model camera from one scene update, robosuite's visibility rules:
    visual geoms only, no sites (collision geoms and the target markers stay hidden)."""

    def __init__(self, model: mujoco.MjModel, geom_lut: np.ndarray, camera: str, size: int = HEIGHT) -> None:
        option = mujoco.MjvOption()
        option.geomgroup[:] = 0
        option.geomgroup[VISUAL_GEOM_GROUP] = 1
        option.sitegroup[:] = 0
        # robosuite's models size the offscreen buffer for their own cameras; a larger frame needs more
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), size)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), size)
        super().__init__(model, size, size, geom_lut, option)
        self.camera = camera

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[override]
        rgb, mask = super().render(data, self.camera)
        assert mask is not None
        return rgb, mask


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, c) or "" for c in range(model.ncam)]


def camera_id(model: mujoco.MjModel, task: str, camera: str) -> int:
    """The model camera's id, or a BuiltinError naming the task's cameras."""
    if camera not in camera_names(model):
        raise BuiltinError(
            f"{NAME}: robosuite's {task} has no camera {camera!r}; it has {', '.join(camera_names(model))}"
        )
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)


class Simulator:
    """The robosuite env + renderer of one task and camera; reused across episodes."""

    def __init__(self, task: str, camera: str, size: int = HEIGHT) -> None:
        self.task, self.spec, self.size = task, task_spec(task), size
        self.env = make_env(task)
        self.model: mujoco.MjModel = self.env.sim.model._model
        self.data: mujoco.MjData = self.env.sim.data._data
        try:
            self.cam_id = camera_id(self.model, task, camera)
            lut = geom_gt_ids(self.model, gt_assignment(self.model, self.env, task))
            self.renderer = Renderer(self.model, lut, camera, size)
        except BaseException:
            self.env.close()
            raise
        self.fovy = float(self.model.cam_fovy[self.cam_id])
        self.object_bodies = [self.data.body(body).id for _, body in self.spec.objects]
        # each robot's base orientation (world <- base): OSC_POSE takes its deltas in that frame
        self.base_xmat = [
            self.data.body(f"{r.robot_model.naming_prefix}base").xmat.reshape(3, 3).copy()
            for r in self.env.robots
        ]

    def reset(self, seed: int, episode: int) -> dict[str, np.ndarray]:
        """robosuite's randomised reset, seeded by (seed, episode) whatever ran before.

        robosuite 1.5.1 samples from the global NumPy generator, 1.5.2 from ``env.rng``: both
        are seeded here, and the global state is restored afterwards."""
        saved = np.random.get_state()
        rng = mw_hammer.episode_rng(seed, episode)
        np.random.seed(rng.integers(2**32 - 1))
        if isinstance(getattr(self.env, "rng", None), np.random.Generator):
            self.env.rng.bit_generator.state = np.random.default_rng(rng.integers(2**63)).bit_generator.state
        try:
            return self.env.reset()
        finally:
            np.random.set_state(saved)

    def grasp_point(self) -> np.ndarray:
        if self.spec.grasp:
            return self.data.site(self.spec.grasp).xpos.copy()
        return self.data.xpos[self.object_bodies[0]].copy()

    def goals(self, hands: np.ndarray) -> np.ndarray:
        """(2,3) each arm's goal in a two-arm task: its reach site (or its hand) plus its offset."""
        two = self.spec.two_arm
        assert two is not None
        points = [self.data.site(s).xpos if s else hand for s, hand in zip(two.reach, hands, strict=True)]
        return np.asarray(points, np.float64) + np.asarray(two.offset)

    def policy(
        self, obs: dict[str, np.ndarray], frames: int
    ) -> Callable[[int, dict[str, np.ndarray]], np.ndarray]:
        """The scripted controller of one episode: action(t, obs) at step t of `frames`."""
        two = self.spec.two_arm
        if two is None:
            grasp = self.grasp_point()
            after = np.asarray(self.spec.after)

            def act(t: int, obs: dict[str, np.ndarray]) -> np.ndarray:
                nonlocal grasp
                if t / frames < CLOSE_AT:
                    grasp = self.grasp_point()  # follow the object until the gripper closes
                return scripted_action(t, frames, obs["robot0_eef_pos"], grasp, after)

            return act
        start = hand_positions(obs)
        goals = self.goals(start)
        afters = np.asarray(two.after)

        def act2(t: int, obs: dict[str, np.ndarray]) -> np.ndarray:
            hands = hand_positions(obs)
            now = self.goals(start)
            for r in range(2):
                if arm_phase(t, frames, r) < CLOSE_AT:
                    goals[r] = now[r]  # follow the handle until this arm's gripper closes
            return two_arm_action(t, frames, hands, start, goals, afters, self.base_xmat, two.grippers)

        return act2

    def state(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.spec.two_arm is None:
            return state_of(obs)
        return two_arm_state(obs, self.spec.two_arm.grippers)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        return self.renderer.render(self.data)

    def close(self) -> None:
        self.renderer.close()
        self.env.close()


def state_of(obs: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([obs["robot0_eef_pos"], obs["robot0_eef_quat"], obs["robot0_gripper_qpos"]]).astype(
        np.float32
    )


def two_arm_state(obs: dict[str, np.ndarray], grippers: bool) -> np.ndarray:
    parts = []
    for r in range(2):
        parts += [obs[f"robot{r}_eef_pos"], obs[f"robot{r}_eef_quat"]]
        if grippers:
            parts.append(obs[f"robot{r}_gripper_qpos"])
    return np.concatenate(parts).astype(np.float32)


def hand_positions(obs: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([obs["robot0_eef_pos"], obs["robot1_eef_pos"]]).astype(np.float64)


CLOSE_AT = 0.6  # fraction of the episode at which the gripper starts closing


def waypoint(phase: float, grasp: np.ndarray, after: np.ndarray) -> tuple[np.ndarray, float]:
    """(target, grip) at `phase` in [0,1) of the script: above the grasp point, down, close, move by `after`."""
    if phase < 0.35:
        return grasp + np.array([0.0, 0.0, 0.1]), -1.0
    if phase < CLOSE_AT:
        return grasp, -1.0
    if phase < 0.75:
        return grasp, 1.0
    return grasp + after, 1.0


def scripted_action(t: int, frames: int, eef: np.ndarray, grasp: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Action at step t of `frames`: above the grasp point, down to it, close, then move by `after`."""
    target, grip = waypoint(t / frames, grasp, after)
    delta = np.clip((target - eef) / 0.05 * 0.6, -1.0, 1.0)  # OSC_POSE: 1.0 = 5 cm per step
    return np.concatenate([delta, np.zeros(3), [grip]]).astype(np.float32)


def arm_phase(t: int, frames: int, arm: int) -> float:
    """Where arm `arm` is in its own script at step t: negative while it has not started."""
    delay = TWO_ARM_DELAY[arm]
    return (t / frames - delay) / (1.0 - delay)


def two_arm_action(
    t: int,
    frames: int,
    hands: np.ndarray,
    start: np.ndarray,
    goals: np.ndarray,
    afters: np.ndarray,
    base_xmat: list[np.ndarray],
    grippers: bool,
) -> np.ndarray:
    """Both robots' actions at step t: each arm's script towards its goal on its own clock (it
    holds its start until then), plus its sway; world deltas rotated into each robot's base frame."""
    parts = []
    for r in range(2):
        phase = arm_phase(t, frames, r)
        target, grip = waypoint(phase, goals[r], afters[r]) if phase >= 0 else (start[r].copy(), -1.0)
        amplitude, axis, period = SWAY[r]
        target = target.copy()
        target[axis] += amplitude * np.sin(2 * np.pi * t / period)
        world = (target - hands[r]) / 0.05 * 0.6  # OSC_POSE: 1.0 = 5 cm per step
        delta = np.clip(base_xmat[r].T @ world, -1.0, 1.0)
        parts += [delta, np.zeros(3)] + ([[grip]] if grippers else [])
    return np.concatenate(parts).astype(np.float32)


def rollout(sim: Simulator, seed: int, episode: int, frames: int) -> writer.Item:
    """One scripted episode; frame t is the observation before action t."""
    obs = sim.reset(seed, episode)
    act = sim.policy(obs, frames)
    images, masks, actions, states, opos, cpos, cmat, ostate, hands = ([] for _ in range(9))
    for t in range(frames):
        rgb, mask = sim.observe()
        action = act(t, obs)
        images.append(rgb)
        masks.append(mask)
        actions.append(action)
        states.append(sim.state(obs))
        if sim.spec.two_arm is not None:
            hands.append(hand_positions(obs).astype(np.float32))
        opos.append(sim.data.xpos[sim.object_bodies].astype(np.float32))
        cpos.append(sim.data.cam_xpos[sim.cam_id].astype(np.float32))
        cmat.append(sim.data.cam_xmat[sim.cam_id].reshape(3, 3).astype(np.float32))
        ostate.append(np.asarray(obs["object-state"], np.float32))
        obs, _, _, _ = sim.env.step(action)
    extra = {
        "object_pos": np.stack(opos),
        "camera_pos": np.stack(cpos),
        "camera_xmat": np.stack(cmat),
        "camera_fovy": np.full(len(images), sim.fovy, np.float32),
        "object_state": np.stack(ostate),
    }
    if hands:
        extra["hand_pos"] = np.stack(hands)
    return writer.Item(
        images=np.stack(images),
        masks=np.stack(masks),
        actions=np.stack(actions),
        states=np.stack(states),
        task=sim.spec.text,
        extra=extra,
    )


def project(
    points: np.ndarray, cam_pos: np.ndarray, cam_xmat: np.ndarray, fovy: float, size: int = HEIGHT
) -> np.ndarray:
    """World points (n,3) -> pixel (row, col) (n,2) in a size x size frame of a MuJoCo camera
    at `cam_pos` with orientation `cam_xmat` (columns: image right, image up, backwards)."""
    rel = (np.asarray(points, np.float64).reshape(-1, 3) - cam_pos) @ np.asarray(cam_xmat, np.float64)
    f = (size / 2) / np.tan(np.deg2rad(fovy) / 2)
    depth = -rel[:, 2]
    return np.stack([size / 2 - f * rel[:, 1] / depth, size / 2 + f * rel[:, 0] / depth], axis=1)


def spec(options: dict[str, Any]) -> writer.Spec:
    task = options["task"]
    gt_attrs = {
        "camera": {"name": options["camera"]},
        "robosuite_version": importlib.metadata.version("robosuite"),
        "object_pos": f"world position (x,y,z) of each object's root body per frame, ids {first_object_id(task)}.. in order",
        "camera_pos": "the camera's world position per frame",
        "camera_xmat": "the camera's orientation per frame (MuJoCo: looks along -z, +y up)",
        "camera_fovy": "the camera's vertical field of view per frame, degrees",
        "object_state": "robosuite's object-state observation per frame",
    }
    if n_robots(task) == 2:
        gt_attrs["hand_pos"] = "world position (x,y,z) of each robot's hand (robot0, robot1) per frame"
    return writer.Spec(
        generator=NAME,
        repo_id=f"soft/{NAME}",
        fps=CONTROL_FREQ,
        height=int(options.get("size", HEIGHT)),
        width=int(options.get("size", WIDTH)),
        action_names=action_names(task),
        state_names=state_names(task),
        gt_names=gt_names(task),
        options=options,
        robot_type="panda" if n_robots(task) == 1 else "panda_x2",
        gt_attrs=gt_attrs,
    )


def generate(
    root: Path,
    *,
    task: str = DEFAULTS["task"],
    camera: str = DEFAULTS["camera"],
    frames: int = DEFAULTS["frames"],
    episodes: int = DEFAULTS["episodes"],
    seed: int = DEFAULTS["seed"],
    size: int = DEFAULTS["size"],
    progress: bool = True,
    force: bool = False,
) -> Path:
    """Write `episodes` scripted episodes of robosuite's `task` seen from `camera` to `root` (resumable)."""
    task_spec(str(task))  # an unknown task fails before robosuite is even imported
    if int(frames) < 1:
        raise BuiltinError(f"{NAME}: frames must be >= 1, got {frames}")
    if not 32 <= int(size) <= 2048:
        raise BuiltinError(
            f"{NAME}: size (the square frame's side in pixels) must be in 32..2048, got {size}"
        )
    camera = resolve_camera(str(task), str(camera))
    options = {
        "task": str(task),
        "camera": camera,
        "frames": int(frames),
        "episodes": int(episodes),
        "seed": int(seed),
    }
    if int(size) != HEIGHT:  # datasets written before this option keep their identity
        options["size"] = int(size)
    sim: Simulator | None = None

    def make_item(i: int) -> writer.Item:
        nonlocal sim
        sim = sim or Simulator(str(task), camera, int(size))
        return rollout(sim, int(seed), i, int(frames))

    try:
        return writer.build(root, spec(options), make_item, int(episodes), progress=progress, force=force)
    finally:
        if sim is not None:
            sim.close()
