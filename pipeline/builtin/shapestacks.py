"""Static Shapestacks-like scenes: stacks of 2-6 cubes, cylinders and spheres.

Each image j of batch i is drawn from ``np.random.default_rng((seed, i, j))``:
the number of shapes, each shape's type (a sphere only on top: nothing rests on
it), size, colour, small offsets from the centre line (as in Shapestacks, so
some stacks look unstable), wall and floor colours, the light, and a camera
jittered around the stack. Scenes are posed directly (no physics), so every
image is a stack resting shape on shape.

Layout: images are grouped into episodes of ``IMAGES_PER_EPISODE`` (50; the last
may be shorter), which keeps LeRobot's per-episode video encoding cheap and
gives the resumable cache its unit. Frames within an episode are independent
scenes, not a trajectory. There are no actions: ``action`` and
``observation.state`` are 1-d zero vectors (names ``["none"]``). fps is 10
(nominal).

GT ids: 0 background (floor, walls), k = 1..6 the k-th shape from the bottom
(``shape_k``). The GT store also holds ``shape_type`` (F,6) int8 (0 absent,
1 cube, 2 cylinder, 3 sphere) and ``n_shapes`` (F,) int8.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pipeline.builtin import writer
from pipeline.builtin.render import FreeCamera, MaskedRenderer, geom_gt_ids

NAME = "shapestacks_sim"
HEIGHT = WIDTH = 224
FPS = 10
IMAGES_PER_EPISODE = 50
MAX_SHAPES = 6
TYPES = ("cube", "cylinder", "sphere")  # shape_type ids 1, 2, 3
HIDDEN_GROUP = 5  # geoms of absent shapes / unused types go to a group the renderer does not draw
GT_NAMES = {k: f"shape_{k}" for k in range(1, MAX_SHAPES + 1)}
DEFAULTS = {"images": 1000, "seed": 0}
TASK = "static stack of shapes"


def _xml() -> str:
    shapes = "\n".join(
        f"""    <body name="shape_{k}" pos="0 0 {-1 - k}">
      <geom name="s{k}_cube" type="box" size="0.05 0.05 0.05"/>
      <geom name="s{k}_cylinder" type="cylinder" size="0.05 0.05"/>
      <geom name="s{k}_sphere" type="sphere" size="0.05"/>
    </body>"""
        for k in range(1, MAX_SHAPES + 1)
    )
    return f"""<mujoco model="shapestacks">
  <visual><global offwidth="{WIDTH}" offheight="{HEIGHT}" fovy="45"/><quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1="0.55 0.55 0.55" rgb2="0.45 0.45 0.45"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.5 -0.5 1.5" dir="-0.3 0.3 -1" diffuse="0.7 0.7 0.7" castshadow="false"/>
    <geom name="floor" type="plane" size="1.5 1.5 0.05" material="floor"/>
    <geom name="wall_back" type="box" pos="0 0.8 0.75" size="1.5 0.02 0.75"/>
    <geom name="wall_left" type="box" pos="-0.8 0 0.75" size="0.02 1.5 0.75"/>
    <geom name="wall_right" type="box" pos="0.8 0 0.75" size="0.02 1.5 0.75"/>
{shapes}
  </worldbody>
</mujoco>"""


class Scene:
    """One compiled model whose shape slots are re-posed, re-sized and re-coloured per image."""

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_string(_xml())
        self.data = mujoco.MjData(self.model)
        lut = geom_gt_ids(self.model, {f"shape_{k}": k for k in range(1, MAX_SHAPES + 1)})
        self.renderer = MaskedRenderer(self.model, HEIGHT, WIDTH, lut)
        m = self.model
        self.gid = {
            (k, t): mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"s{k}_{t}")
            for k in range(1, MAX_SHAPES + 1)
            for t in TYPES
        }
        self.bid = {
            k: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"shape_{k}") for k in range(1, MAX_SHAPES + 1)
        }
        self.walls = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
            for n in ("wall_back", "wall_left", "wall_right")
        ]
        self.floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self.light = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, "key")

    def pose(self, rng: np.random.Generator) -> tuple[FreeCamera, np.ndarray]:
        """Randomise the scene in place; returns the camera and the shape types (MAX_SHAPES,) int8."""
        m = self.model
        n = int(rng.integers(2, MAX_SHAPES + 1))
        types = np.zeros(MAX_SHAPES, dtype=np.int8)
        z = 0.0
        for k in range(1, MAX_SHAPES + 1):
            for t in TYPES:
                m.geom_group[self.gid[k, t]] = HIDDEN_GROUP
            if k > n:
                m.body_pos[self.bid[k]] = (0, 0, -1 - k)
                continue
            t = int(rng.integers(0, 2)) if k < n else int(rng.integers(0, 3))  # sphere only on top
            name = TYPES[t]
            g = self.gid[k, name]
            types[k - 1] = t + 1
            r = rng.uniform(0.03, 0.06)
            half_h = r if name != "cylinder" else rng.uniform(0.03, 0.06)
            m.geom_size[g] = (
                (r, r, r) if name == "cube" else ((r, half_h, 0) if name == "cylinder" else (r, 0, 0))
            )
            m.geom_group[g] = 0
            m.geom_rgba[g] = (*_vivid(rng), 1.0)
            off = rng.uniform(-0.25, 0.25, 2) * r if k > 1 else rng.uniform(-0.03, 0.03, 2)
            m.body_pos[self.bid[k]] = (off[0], off[1], z + half_h)
            yaw = rng.uniform(0, np.pi)
            m.body_quat[self.bid[k]] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
            z += 2 * half_h
        for w in self.walls:
            m.geom_rgba[w] = (*rng.uniform(0.2, 0.9, 3), 1.0)
        m.light_pos[self.light] = (rng.uniform(-0.6, 0.6), rng.uniform(-0.9, -0.2), rng.uniform(1.0, 2.0))
        m.light_dir[self.light] = -m.light_pos[self.light] / np.linalg.norm(m.light_pos[self.light])
        m.light_diffuse[self.light] = np.full(3, rng.uniform(0.5, 0.9))
        mujoco.mj_kinematics(m, self.data)
        cam = FreeCamera(
            lookat=(0.0, 0.0, z / 2),
            distance=float(max(0.45, 1.15 * z + 0.25) * rng.uniform(0.9, 1.1)),
            azimuth=float(90 + rng.uniform(-35, 35)),
            elevation=float(rng.uniform(-30, -8)),
        )
        return cam, types

    def close(self) -> None:
        self.renderer.close()


def _vivid(rng: np.random.Generator) -> np.ndarray:
    """A saturated random colour (HSV with high saturation/value), as Shapestacks' shapes are."""
    import colorsys

    return np.array(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0)))


def render_batch(scene: Scene, seed: int, batch: int, n: int) -> writer.Item:
    images, masks, types = [], [], []
    for j in range(n):
        cam, t = scene.pose(np.random.default_rng((seed, batch, j)))
        rgb, mask = scene.renderer.render(scene.data, cam)
        images.append(rgb)
        masks.append(mask)
        types.append(t)
    ty = np.stack(types)
    zeros = np.zeros((n, 1), dtype=np.float32)
    return writer.Item(
        images=np.stack(images),
        masks=np.stack(masks),
        actions=zeros,
        states=zeros,
        task=TASK,
        extra={"shape_type": ty, "n_shapes": (ty > 0).sum(1).astype(np.int8)},
    )


def spec(options: dict[str, Any]) -> writer.Spec:
    return writer.Spec(
        generator=NAME,
        repo_id=f"soft/{NAME}",
        fps=FPS,
        height=HEIGHT,
        width=WIDTH,
        action_names=("none",),
        state_names=("none",),
        gt_names=GT_NAMES,
        options=options,
        gt_attrs={
            "shape_type": {"0": "absent", "1": "cube", "2": "cylinder", "3": "sphere"},
            "images_per_episode": IMAGES_PER_EPISODE,
        },
    )


def generate(
    root: Path, *, seed: int = 0, images: int = 1000, progress: bool = True, force: bool = False
) -> Path:
    images = int(images)
    if images < 1:
        raise ValueError(f"{NAME}: images must be >= 1, got {images}")
    n_batches = -(-images // IMAGES_PER_EPISODE)
    scene: Scene | None = None

    def make_item(i: int) -> writer.Item:
        nonlocal scene
        scene = scene or Scene()
        return render_batch(scene, seed, i, min(IMAGES_PER_EPISODE, images - i * IMAGES_PER_EPISODE))

    try:
        return writer.build(
            root,
            spec({"images": images, "seed": int(seed)}),
            make_item,
            n_batches,
            progress=progress,
            force=force,
        )
    finally:
        if scene is not None:
            scene.close()
