"""Shared MuJoCo offscreen rendering, ground-truth mask and contact-sheet helpers.

Every built-in dataset renders an RGB image and a per-pixel geom id map from the
same scene update, then maps geom -> body -> (nearest named ancestor body) to one
ground-truth id per object. Shadows and reflections are off: on the CPU they
cost ~3x the frame time and add nothing a segmenter should rely on.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

# MuJoCo picks its GL backend when it is first imported; default to EGL (Mesa, CPU) here.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from pipeline.builtin.errors import BuiltinError

GL_BACKENDS = ("egl", "osmesa")
GL_INSTALL_HINT = (
    "install Mesa's offscreen GL: `apt-get install libegl1 libgl1-mesa-dri` (for MUJOCO_GL=egl) "
    "or `apt-get install libosmesa6` (for MUJOCO_GL=osmesa)"
)


class RenderBackendError(BuiltinError, RuntimeError):
    """No working OpenGL backend for MuJoCo offscreen rendering."""


def _probe_backend(backend: str) -> bool:
    """True when a fresh interpreter can render with MUJOCO_GL=backend (the backend is fixed per process)."""
    code = (
        "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
        "r = mujoco.Renderer(m, 8, 8); r.update_scene(mujoco.MjData(m)); r.render()"
    )
    env = {**os.environ, "MUJOCO_GL": backend}
    try:
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A renderer with shadows/reflections off, or a RenderBackendError saying what was tried."""
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # mujoco raises various errors when no GL context can be made
        current = os.environ.get("MUJOCO_GL", "")
        others = [b for b in GL_BACKENDS if b != current]
        working = [b for b in others if _probe_backend(b)]
        tried = [f"MUJOCO_GL={current!r} in this process ({type(exc).__name__}: {exc})"]
        tried += [
            f"MUJOCO_GL={b!r} in a fresh process ({'works' if b in working else 'failed'})" for b in others
        ]
        fix = f"rerun with MUJOCO_GL={working[0]}" if working else GL_INSTALL_HINT
        msg = f"MuJoCo offscreen rendering failed; tried {'; '.join(tried)}. Fix: {fix}"
        raise RenderBackendError(msg) from exc
    flags = renderer.scene.flags
    flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
    return renderer


@dataclass(frozen=True)
class FreeCamera:
    """A look-at camera (MuJoCo free camera); always upright, unlike some model cameras."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float

    def mjv(self) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self.lookat
        cam.distance = self.distance
        cam.azimuth = self.azimuth
        cam.elevation = self.elevation
        return cam


def geom_gt_ids(model: mujoco.MjModel, assign: Mapping[str, int]) -> np.ndarray:
    """Lookup table geom id -> ground-truth id: the nearest ancestor body (itself included)
    whose name is in `assign` gives the id; geoms under no listed body are background (0).

    Naming a subtree (e.g. a gripper under the arm's root body) overrides its root's id.
    """
    body_gt = np.zeros(model.nbody, dtype=np.uint8)
    for b in range(model.nbody):
        walk = b
        while True:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, walk)
            if name in assign:
                body_gt[b] = assign[name]
                break
            if walk == 0:
                break
            walk = int(model.body_parentid[walk])
    return body_gt[model.geom_bodyid]


class MaskedRenderer:
    """Renders RGB and a GT instance mask (uint8 ids via a geom lookup table) from one scene update."""

    def __init__(
        self,
        model: mujoco.MjModel,
        height: int,
        width: int,
        geom_lut: np.ndarray,
        scene_option: mujoco.MjvOption | None = None,
    ):
        self.model = model
        self.renderer = make_renderer(model, height, width)
        self.geom_lut = geom_lut
        self.scene_option = scene_option  # which geom and site groups show (None: MuJoCo's default)
        # drawn into the scene after each update, outside the physics: shifts.Distractor-like objects
        # with shape (mjtGeom), size, pos and rgba; they are background (0) in the mask
        self.extra_geoms: tuple = ()

    def render(
        self, data: mujoco.MjData, camera: FreeCamera | mujoco.MjvCamera | str, with_mask: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """`camera`: a free look-at camera, an MjvCamera, or the name of a model camera."""
        cam = camera.mjv() if isinstance(camera, FreeCamera) else camera
        r = self.renderer
        r.update_scene(data, cam, scene_option=self.scene_option)
        add_geoms(r.scene, self.extra_geoms)
        rgb = r.render()
        if not with_mask:
            return rgb, None
        r.enable_segmentation_rendering()
        try:
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        return rgb, seg_to_mask(seg, self.geom_lut)

    def close(self) -> None:
        self.renderer.close()


def add_geoms(scene: mujoco.MjvScene, geoms) -> None:
    """Append visual-only geoms (shape, size, pos, rgba) to a rendered scene, upright."""
    for g in geoms:
        if scene.ngeom >= scene.maxgeom:
            raise RuntimeError(f"scene holds {scene.maxgeom} geoms; no room for another")
        mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom],
            type=int(g.shape),
            size=np.asarray(g.size, np.float64),
            pos=np.asarray(g.pos, np.float64),
            mat=np.eye(3).ravel(),
            rgba=np.asarray(g.rgba, np.float32),
        )
        # mjv_initGeom leaves segid as it was in that slot of the scene buffer; MuJoCo's segmentation
        # render indexes a table of the scene's geoms by it (IndexError on a stale value). -1 draws
        # the geom as background there, occluding what lies behind it, as the mask should.
        scene.geoms[scene.ngeom].segid = -1
        scene.ngeom += 1


def seg_to_mask(seg: np.ndarray, geom_lut: np.ndarray) -> np.ndarray:
    """(H,W,2) [objid, objtype] from MuJoCo's segmentation render -> (H,W) uint8 GT ids."""
    objid, objtype = seg[..., 0], seg[..., 1]
    is_geom = (objtype == int(mujoco.mjtObj.mjOBJ_GEOM)) & (objid >= 0)
    mask = np.zeros(objid.shape, dtype=np.uint8)
    mask[is_geom] = geom_lut[objid[is_geom]]
    return mask


def project_points(
    camera: FreeCamera, points: np.ndarray, height: int, width: int, fovy: float = 45.0
) -> np.ndarray:
    """World points (n,3) -> pixel (row, col) (n,2) in the image a FreeCamera renders
    (MuJoCo's free-camera convention; `fovy` = model.vis.global_.fovy)."""
    az, el = np.deg2rad(camera.azimuth), np.deg2rad(camera.elevation)
    fwd = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    up = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    right = np.cross(fwd, up)
    pos = np.asarray(camera.lookat) - camera.distance * fwd
    rel = np.asarray(points, dtype=np.float64).reshape(-1, 3) - pos
    z = rel @ fwd
    f = (height / 2) / np.tan(np.deg2rad(fovy) / 2)
    col = width / 2 + f * (rel @ right) / z
    row = height / 2 - f * (rel @ up) / z
    return np.stack([row, col], axis=1)


def palette(n: int) -> np.ndarray:
    """n distinct RGB colours (uint8); index 0 (background) is black."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    cols = [(0, 0, 0)] + [tuple(int(255 * c) for c in cmap(i % 10)[:3]) for i in range(n - 1)]
    return np.array(cols, dtype=np.uint8)


def overlay(image: np.ndarray, mask: np.ndarray, n_ids: int, alpha: float = 0.5) -> np.ndarray:
    """Image with GT ids blended in (background untouched) and id boundaries drawn white."""
    pal = palette(max(n_ids, int(mask.max()) + 1))
    out = image.astype(np.float32)
    fg = mask > 0
    out[fg] = (1 - alpha) * out[fg] + alpha * pal[mask[fg]]
    edge = np.zeros_like(fg)
    edge[:-1] |= mask[:-1] != mask[1:]
    edge[:, :-1] |= mask[:, :-1] != mask[:, 1:]
    out[edge] = 255
    return out.astype(np.uint8)


def contact_sheet(
    path: Path,
    images: Sequence[np.ndarray],
    masks: Sequence[np.ndarray],
    names: Mapping[int, str],
    title: str = "",
    cols: int = 6,
) -> Path:
    """PNG grid: each tile is the raw image above its GT overlay; a legend maps colours to names."""
    from PIL import Image, ImageDraw

    n_ids = max(names) + 1 if names else 1
    h, w = images[0].shape[:2]
    rows = (len(images) + cols - 1) // cols
    legend_h = 18 * ((len(names) + 3) // 4) + 24
    sheet = Image.new("RGB", (cols * w, rows * 2 * h + legend_h), (255, 255, 255))
    for i, (img, m) in enumerate(zip(images, masks, strict=True)):
        r, c = divmod(i, cols)
        sheet.paste(Image.fromarray(img), (c * w, r * 2 * h))
        sheet.paste(Image.fromarray(overlay(img, m, n_ids)), (c * w, r * 2 * h + h))
    draw = ImageDraw.Draw(sheet)
    pal = palette(n_ids)
    y0 = rows * 2 * h + 4
    draw.text((4, y0), title, fill=(0, 0, 0))
    for k, (gid, name) in enumerate(sorted(names.items())):
        x, y = 4 + (k % 4) * (cols * w // 4), y0 + 18 + 18 * (k // 4)
        draw.rectangle([x, y, x + 12, y + 12], fill=tuple(int(v) for v in pal[gid]), outline=(0, 0, 0))
        draw.text((x + 16, y), f"{gid}: {name}", fill=(0, 0, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path
