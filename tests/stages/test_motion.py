import numpy as np
import pytest

from pipeline.core.errors import ConfigError
from pipeline.core.stage import FitContext
from schemas.specs import spec
from stages.motion import STAGE, Params, compute, fit, select_fit_frames

GRID = 8  # 8 x 8 patches of 14 px: 112-px frames
PATCH = 14
SIZE = GRID * PATCH


def _table(seed: int = 0) -> np.ndarray:
    """A textured, still background (furniture) of (SIZE, SIZE, 3) uint8."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(60, 200, (GRID * 2, GRID * 2, 3), dtype=np.uint8)
    return np.kron(coarse, np.ones((PATCH // 2, PATCH // 2, 1), dtype=np.uint8))


def _episode(n: int = 12) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Frames with a red block (the arm) sliding across row 1-2 and a blue block (a movable object
    that never moves) at rows 5-6, cols 5-6; returns frames, the still object's patch mask and the
    moving block's patch (row, col) in each frame."""
    frames, where = [], []
    for t in range(n):
        img = _table().copy()
        img[5 * PATCH : 7 * PATCH, 5 * PATCH : 7 * PATCH] = (30, 40, 220)
        col = t * (GRID - 2) // (n - 1)
        img[PATCH : 3 * PATCH, col * PATCH : (col + 2) * PATCH] = (230, 20, 20)
        frames.append(img)
        where.append((1, col))
    still = np.zeros((GRID, GRID), dtype=bool)
    still[5:7, 5:7] = True
    return np.stack(frames), still, where


def _inputs(frames: np.ndarray, episode: int = 3) -> dict[str, np.ndarray]:
    f = frames.shape[0]
    return {
        "frames/image": frames,
        "frames/episode_index": np.full(f, episode, np.int64),
        "frames/frame_index": np.arange(f, dtype=np.int64),
        "attend/grid_shape": np.tile(np.array([GRID, GRID], np.int16), (f, 1)),
    }


def _fit(frames: np.ndarray, p: Params | None = None, episode: int = 3) -> dict[str, np.ndarray]:
    p = p or Params()
    ctx = FitContext(np.array([episode]), np.array([0]), np.array([frames.shape[0]]), frames.shape[0])
    rows = select_fit_frames(p, ctx)
    return fit(p, {k: v[rows] for k, v in _inputs(frames, episode).items()})


def test_the_moving_block_moves_and_the_still_object_and_the_table_do_not():
    frames, still, where = _episode()
    out = compute(Params(), _inputs(frames), _fit(frames))
    spec("motion/moving").check(out["motion/moving"])
    moving = out["motion/moving"].astype(np.float32).reshape(-1, GRID, GRID)
    for t, (r, c) in enumerate(where):
        block = np.zeros((GRID, GRID), dtype=bool)
        block[r : r + 2, c : c + 2] = True
        assert (moving[t][block] >= 0.9).all(), f"frame {t}: the block is not seen moving"
        # the movable object that never moves stays still: the cue never calls it moving
        assert (moving[t][still] == 0).all()
        assert moving[t][~block & ~still].max() <= 0.5  # the table, except where the block just left


def _hovering(n: int = 12, hover: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The red block hovers at patches (1-2, 1-2) for `hover` of `n` frames and is at (1-2, 5-6)
    in the rest; the blue block never moves. Returns frames and background removal's keep mask
    (both blocks kept, every other patch dropped) as (F, GRID·GRID) bool."""
    frames, keep = [], []
    for t in range(n):
        img = _table().copy()
        kept = np.zeros((GRID, GRID), dtype=bool)
        img[5 * PATCH : 7 * PATCH, 5 * PATCH : 7 * PATCH] = (30, 40, 220)
        kept[5:7, 5:7] = True
        col = 1 if t < hover else 5
        img[PATCH : 3 * PATCH, col * PATCH : (col + 2) * PATCH] = (230, 20, 20)
        kept[1:3, col : col + 2] = True
        frames.append(img)
        keep.append(kept.reshape(-1))
    return np.stack(frames), np.stack(keep)


def test_the_background_reference_sees_an_arm_that_hovers_where_the_median_does_not():
    frames, keep = _hovering()
    hover = np.zeros((GRID, GRID), dtype=bool)
    hover[1:3, 1:3] = True
    still = np.zeros((GRID, GRID), dtype=bool)
    still[5:7, 5:7] = True
    inputs = {**_inputs(frames), "background/keep": keep}
    moving = {}
    for reference in ("median", "background"):
        p = Params(reference=reference)
        out = compute(p, inputs, fit(p, inputs))["motion/moving"].astype(np.float32)
        moving[reference] = out.reshape(-1, GRID, GRID)
    # the median holds the block where it hovers for most of the episode: it reads still there
    assert (moving["median"][0][hover] == 0).all()
    # the still picture from only the frames where those patches were background is the table
    assert (moving["background"][0][hover] >= 0.9).all()
    # the blue block is kept in every frame: no frame shows its background, so the plain median
    # stands in and the object that never moves stays still
    assert (moving["background"][:, still] == 0).all()
    assert moving["background"][0][~hover & ~still].max() == 0


def test_a_frame_where_most_of_the_picture_changed_has_no_cue():
    frames, _, _ = _episode()
    shifted = frames.copy()
    shifted[4] = 255 - shifted[4]  # the camera moved, or the light changed
    out = compute(Params(), _inputs(shifted), _fit(frames))
    moving = out["motion/moving"].astype(np.float32)
    assert np.isnan(moving[4]).all()
    assert np.isfinite(np.delete(moving, 4, axis=0)).all()


def test_a_batch_of_unrelated_pictures_is_no_video_and_has_no_cue():
    # shapestacks-like: every "frame" of the episode is another scene, so nothing is still
    scenes = np.stack([_table(seed) for seed in range(12)])
    out = compute(Params(), _inputs(scenes), _fit(scenes))["motion/moving"].astype(np.float32)
    assert np.isnan(out).all()
    frames, _, _ = _episode()
    assert np.isfinite(
        compute(Params(), _inputs(frames), _fit(frames))["motion/moving"].astype(np.float32)
    ).all()


def test_fit_samples_every_episode_spread_in_time():
    p = Params(samples=4)
    ctx = FitContext(np.array([0, 1, 2]), np.array([0, 20, 22]), np.array([20, 22, 22]), 22)
    rows = select_fit_frames(p, ctx)
    np.testing.assert_array_equal(rows, [0, 1, 6, 7, 13, 14, 19, 20, 21])  # each with its next frame


def test_an_episode_the_fit_did_not_see_is_an_error_naming_it():
    frames, _, _ = _episode()
    with pytest.raises(ValueError, match="episode 9 .*not in the fit"):
        compute(Params(), _inputs(frames, episode=9), _fit(frames, episode=3))


def test_a_fit_on_another_grid_is_an_error():
    frames, _, _ = _episode()
    with pytest.raises(ValueError, match="rerun the stage"):
        compute(Params(cells=2), _inputs(frames), _fit(frames, Params(cells=7)))


@pytest.mark.parametrize(
    "kw",
    [
        {"samples": 0},
        {"cells": 0},
        {"pixel_threshold": 0},
        {"pixel_threshold": 300},
        {"max_changed": 0},
        {"reference": "mode"},
        {"max_step_change": 0},
    ],
)
def test_bad_params_are_config_errors(kw):
    with pytest.raises(ConfigError, match="motion"):
        Params(**kw)


def test_stage_declaration():
    assert STAGE.writes == ("motion/moving",)
    assert set(STAGE.fit_reads) <= set(STAGE.reads) | {"background/keep"}
