"""Visual distribution shifts applied to a simulator at rollout, never in the demonstrations.

A shift changes what the camera sees and nothing the policy's state or the task depends on:

- ``distractors``: 1-3 extra objects (box, sphere, cylinder, capsule, ellipsoid; 2-4 cm; a random
  saturated colour away from red) resting on the table. They are drawn into the rendered scene (MuJoCo user
  geoms), so they take no part in the physics: the task objects, the arm and the state vector
  are exactly those of the unshifted episode. Each is placed where, at reset, it covers no pixel
  of a task object, the gripper or the arm (checked on the ground-truth mask), and at least
  `MIN_GAP_M` from every task object on the table.
- ``texture``: every furniture geom (ground-truth background: table, walls, floor) gets another
  background material of the scene or a plain colour, tinted.
- ``lighting``: each light's direction turns by up to 45°, its diffuse intensity scales by
  0.4-1.6 and its colour by 0.7-1.3 per channel; the headlight scales with it.
- ``camera``: the look-at camera moves by up to 3 cm (look-at point), 4 cm (distance),
  6° (azimuth) and 4° (elevation).

`strength` in [0, 1] scales every range (0: no change); the default 1 is the ranges above. Each
draw comes from its own seed, so a scene's shift is the same for every policy and feature set.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from pipeline.builtin.errors import BuiltinError
from pipeline.builtin.render import FreeCamera, MaskedRenderer, project_points

SHIFTS = ("distractors", "texture", "lighting", "camera")
SHAPES = (
    mujoco.mjtGeom.mjGEOM_BOX,
    mujoco.mjtGeom.mjGEOM_SPHERE,
    mujoco.mjtGeom.mjGEOM_CYLINDER,
    mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID,
)
MIN_GAP_M = 0.08  # a distractor's centre from any task object's, on the table plane
IMAGE_MARGIN = 0.04  # distractors project inside the central 92 % of the frame
_PLACEMENT_TRIES = 500
RED_HUE_GAP = 0.08


def parse_shifts(text: str | Sequence[str]) -> tuple[str, ...]:
    """'distractors,lighting' (or a list) -> the shift names, checked."""
    names = [s.strip() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    bad = [s for s in names if s not in SHIFTS]
    if bad or not names:
        raise BuiltinError(f"unknown shift(s) {bad or names}; choose from {', '.join(SHIFTS)}")
    return tuple(dict.fromkeys(names))


@dataclass(frozen=True)
class Distractor:
    shape: int  # mjtGeom
    size: tuple[float, float, float]
    pos: tuple[float, float, float]
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class ShiftDraw:
    """One episode's concrete shift: what `Shifter.apply` sets."""

    name: str
    camera: FreeCamera | None = None
    distractors: tuple[Distractor, ...] = ()
    geom_matid: dict[int, int] = field(default_factory=dict)
    geom_rgba: dict[int, tuple[float, ...]] = field(default_factory=dict)
    light_dir: np.ndarray | None = None
    light_diffuse: np.ndarray | None = None
    headlight_scale: float = 1.0


def table_top(
    model: mujoco.MjModel, data: mujoco.MjData, geom_lut: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """(xy low, xy high, z) of the table: the widest visible background box geom's top face."""
    best, area = -1, 0.0
    for g in range(model.ngeom):
        if geom_lut[g] != 0 or model.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX or model.geom_group[g] > 2:
            continue
        a = float(model.geom_size[g, 0] * model.geom_size[g, 1])
        if a > area:
            best, area = g, a
    if best < 0:
        raise BuiltinError("no table: the scene has no visible background box geom to put distractors on")
    centre, half = data.geom_xpos[best], model.geom_size[best]
    return centre[:2] - half[:2], centre[:2] + half[:2], float(centre[2] + half[2])


def furniture_geoms(model: mujoco.MjModel, geom_lut: np.ndarray) -> list[int]:
    """Visible background geoms (ground-truth id 0, groups 0-2)."""
    return [
        g
        for g in range(model.ngeom)
        if geom_lut[g] == 0 and model.geom_group[g] <= 2 and model.geom_rgba[g, 3] > 0
    ]


def _colour(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A saturated colour away from red, the colour of the built-in tasks' objects (the target
    cup, the hammer's handle): a distractor is another object, not a second target."""
    import colorsys

    hue = rng.uniform(RED_HUE_GAP, 1 - RED_HUE_GAP)
    return (*colorsys.hsv_to_rgb(hue, rng.uniform(0.6, 1.0), rng.uniform(0.5, 1.0)), 1.0)


def _rotate(v: np.ndarray, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(0, max_deg))
    # Rodrigues' rotation of v about axis
    out = v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * axis.dot(v) * (1 - np.cos(angle))
    return out / max(np.linalg.norm(out), 1e-9)


class Shifter:
    """Applies shift draws to one simulator's model and renderer, and undoes them.

    `renderer` is the simulator's MaskedRenderer; the camera a simulator renders with is read from
    and written to `holder.camera`, so the shifted camera reaches every render of the episode.
    """

    def __init__(self, model: mujoco.MjModel, renderer: MaskedRenderer, holder: object):
        self.model, self.renderer, self.holder = model, renderer, holder
        self.base_camera: FreeCamera = holder.camera  # type: ignore[attr-defined]
        self.saved = {
            "geom_matid": model.geom_matid.copy(),
            "geom_rgba": model.geom_rgba.copy(),
            "light_dir": model.light_dir.copy(),
            "light_diffuse": model.light_diffuse.copy(),
            "head_diffuse": model.vis.headlight.diffuse.copy(),
            "head_ambient": model.vis.headlight.ambient.copy(),
        }
        self.active: ShiftDraw | None = None

    # ---- drawing
    def draw(
        self,
        name: str,
        rng: np.random.Generator,
        data: mujoco.MjData,
        avoid_xy: np.ndarray,
        strength: float = 1.0,
    ) -> ShiftDraw:
        """A concrete shift for this episode's scene (call after the simulator's reset)."""
        s = float(np.clip(strength, 0.0, 1.0))
        m, lut = self.model, self.renderer.geom_lut
        if name == "camera":
            c = self.base_camera
            return ShiftDraw(
                name,
                camera=replace(
                    c,
                    lookat=tuple(np.asarray(c.lookat) + rng.uniform(-0.03, 0.03, 3) * s),
                    distance=c.distance + rng.uniform(-0.04, 0.04) * s,
                    azimuth=c.azimuth + rng.uniform(-6, 6) * s,
                    elevation=c.elevation + rng.uniform(-4, 4) * s,
                ),
            )
        if name == "lighting":
            dirs = np.stack([_rotate(d, 45 * s, rng) for d in self.saved["light_dir"]]) if m.nlight else None
            scale = rng.uniform(1 - 0.6 * s, 1 + 0.6 * s, (m.nlight, 1)) * rng.uniform(
                1 - 0.3 * s, 1 + 0.3 * s, (m.nlight, 3)
            )
            return ShiftDraw(
                name,
                light_dir=dirs,
                light_diffuse=np.clip(self.saved["light_diffuse"] * scale, 0, 1) if m.nlight else None,
                headlight_scale=float(rng.uniform(1 - 0.6 * s, 1 + 0.6 * s)),
            )
        if name == "texture":
            geoms = furniture_geoms(m, lut)
            mats = sorted(
                {int(self.saved["geom_matid"][g]) for g in geoms if self.saved["geom_matid"][g] >= 0}
            )
            matid, rgba = {}, {}
            for g in geoms:
                if rng.uniform() >= s:
                    continue
                choice = [-1, *[k for k in mats if k != self.saved["geom_matid"][g]]]
                matid[g] = int(choice[rng.integers(len(choice))])
                rgba[g] = _colour(rng)
            return ShiftDraw(name, geom_matid=matid, geom_rgba=rgba)
        if name == "distractors":
            return ShiftDraw(name, distractors=self._place(rng, data, avoid_xy, s))
        raise BuiltinError(f"unknown shift {name!r}; choose from {', '.join(SHIFTS)}")

    def _place(
        self, rng: np.random.Generator, data: mujoco.MjData, avoid_xy: np.ndarray, s: float
    ) -> tuple[Distractor, ...]:
        if s <= 0:
            return ()
        lo, hi, z = table_top(self.model, data, self.renderer.geom_lut)
        _, mask = self.renderer.render(data, self.holder.camera, with_mask=True)  # type: ignore[attr-defined]
        taken = mask > 0
        h, w = taken.shape
        fovy = float(self.model.vis.global_.fovy)
        out: list[Distractor] = []
        for _ in range(int(rng.integers(1, 4))):
            for _try in range(_PLACEMENT_TRIES):
                half = rng.uniform(0.02, 0.04) * (0.5 + 0.5 * s)
                shape = SHAPES[int(rng.integers(len(SHAPES)))]
                size = (half, half, half)  # radius / half-length / half-extents, whichever the shape reads
                xy = rng.uniform(lo + 0.05, hi - 0.05)
                others = np.asarray([*np.asarray(avoid_xy).reshape(-1, 2), *[d.pos[:2] for d in out]])
                if len(others) and np.min(np.linalg.norm(others - xy, axis=1)) < MIN_GAP_M:
                    continue
                rise = (
                    2 * half if shape == mujoco.mjtGeom.mjGEOM_CAPSULE else half
                )  # a capsule's caps add a radius
                centre = np.array([xy[0], xy[1], z + rise])
                footprint = self._footprint(centre, half, rise, fovy, h, w)
                if footprint is None or (footprint & taken).any():
                    continue
                out.append(Distractor(int(shape), size, tuple(centre), _colour(rng)))
                taken |= footprint
                break
        return tuple(out)

    def _footprint(
        self, centre: np.ndarray, half: float, rise: float, fovy: float, h: int, w: int
    ) -> np.ndarray | None:
        """Pixels a distractor may cover (its projected bounding box, padded), or None when it
        would leave the central part of the frame."""
        box = np.array([half, half, rise])
        corners = centre + box * np.array([[x, y, zz] for x in (-1, 1) for y in (-1, 1) for zz in (-1, 1)])
        rc = project_points(self.holder.camera, corners, h, w, fovy)  # type: ignore[attr-defined]
        (r0, c0), (r1, c1) = rc.min(0), rc.max(0)
        if (
            r0 < IMAGE_MARGIN * h
            or c0 < IMAGE_MARGIN * w
            or r1 > (1 - IMAGE_MARGIN) * h
            or c1 > (1 - IMAGE_MARGIN) * w
        ):
            return None
        pad = 3
        out = np.zeros((h, w), bool)
        out[
            max(0, int(r0) - pad) : int(np.ceil(r1)) + pad, max(0, int(c0) - pad) : int(np.ceil(c1)) + pad
        ] = True
        return out

    # ---- applying
    def apply(self, draw: ShiftDraw | None) -> None:
        """Undo the active shift, then set `draw` (None: the unshifted scene)."""
        m, saved = self.model, self.saved
        m.geom_matid[:] = saved["geom_matid"]
        m.geom_rgba[:] = saved["geom_rgba"]
        m.light_dir[:] = saved["light_dir"]
        m.light_diffuse[:] = saved["light_diffuse"]
        m.vis.headlight.diffuse[:] = saved["head_diffuse"]
        m.vis.headlight.ambient[:] = saved["head_ambient"]
        self.holder.camera = self.base_camera  # type: ignore[attr-defined]
        self.renderer.extra_geoms = ()
        self.active = draw
        if draw is None:
            return
        for g, k in draw.geom_matid.items():
            m.geom_matid[g] = k
        for g, rgba in draw.geom_rgba.items():
            m.geom_rgba[g] = rgba
        if draw.light_dir is not None:
            m.light_dir[:] = draw.light_dir
        if draw.light_diffuse is not None:
            m.light_diffuse[:] = draw.light_diffuse
        if draw.headlight_scale != 1.0:
            m.vis.headlight.diffuse[:] = np.clip(saved["head_diffuse"] * draw.headlight_scale, 0, 1)
            m.vis.headlight.ambient[:] = np.clip(saved["head_ambient"] * draw.headlight_scale, 0, 1)
        if draw.camera is not None:
            self.holder.camera = draw.camera  # type: ignore[attr-defined]
        self.renderer.extra_geoms = draw.distractors
