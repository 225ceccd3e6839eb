"""Visual shifts at rollout (pipeline/builtin/shifts.py through eval-bc's RolloutEnv), on real
MuJoCo renders of both simulators: each changes the picture it should, is seeded, and leaves the
state, the task objects and every later unshifted episode as they were."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.builtin.errors import BuiltinError
from pipeline.builtin.shifts import MIN_GAP_M, SHIFTS, parse_shifts
from pipeline.eval.bc_rollout import RolloutEnv, Scene

pytestmark = pytest.mark.integration

SCENES = (Scene(2000, 1), Scene(2001, 4))


@pytest.fixture(scope="module", params=["mw_hammer", "sim_pickupcup"])
def env(request):
    e = RolloutEnv(request.param, horizon=10)
    yield e
    e.close()


def picture(env: RolloutEnv, scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs = env.reset(scene)
    return obs["observation.image"], obs["observation.state"], env.object_state()


def gt_mask(env: RolloutEnv) -> np.ndarray:
    holder = env.env.sim if env.simulator == "mw_hammer" else env.env
    return holder.renderer.render(env._data(), holder.camera, with_mask=True)[1]


@pytest.mark.parametrize("scene", SCENES)
def test_each_shift_changes_the_picture_and_nothing_the_policy_reads(env, scene):
    plain, state, objects = picture(env, scene)
    for name in SHIFTS:
        image, s, o = picture(env, Scene(scene.base, scene.index, name))
        assert np.abs(image.astype(int) - plain).mean() > 0.1, name
        np.testing.assert_array_equal(s, state, err_msg=name)
        np.testing.assert_array_equal(o, objects, err_msg=name)
    again, _, _ = picture(env, scene)  # the next unshifted episode sees the original scene
    np.testing.assert_array_equal(again, plain)


def test_shifts_are_seeded_by_scene(env):
    for name in SHIFTS:
        a = picture(env, Scene(2000, 1, name))[0]
        b = picture(env, Scene(2000, 1, name))[0]
        c = picture(env, Scene(2000, 2, name))[0]
        c_plain = picture(env, Scene(2000, 2))[0]
        np.testing.assert_array_equal(a, b, err_msg=name)
        assert not np.array_equal(c - c_plain, a - picture(env, Scene(2000, 1))[0]), name


@pytest.mark.parametrize("scene", SCENES)
def test_distractors_and_texture_leave_the_object_pixels_alone(env, scene):
    """Distractors never cover a task object, the gripper or the arm at reset; texture changes
    furniture only. Object pixels on an edge are left out (anti-aliasing blends them with the
    furniture behind), and texture may touch a few pixels of the arm's thin parts, where MuJoCo's
    segmentation says arm but the table shows through: at most 0.5 % of the object pixels."""
    from scipy.ndimage import binary_erosion

    plain, _, _ = picture(env, scene)
    objects = binary_erosion(gt_mask(env) > 0, iterations=2)
    for name, allowed in (("distractors", 0), ("texture", int(0.005 * objects.sum()))):
        image, _, _ = picture(env, Scene(scene.base, scene.index, name))
        changed = (image != plain).any(axis=2)
        assert changed.any(), name
        assert (changed & objects).sum() <= allowed, (
            f"{name} changed {int((changed & objects).sum())} object pixels"
        )


@pytest.mark.parametrize("scene", SCENES)
def test_the_ground_truth_mask_renders_under_each_shift(env, scene):
    """Distractors are background in the mask and cover no task object at reset, and texture and
    lighting move no pixel of the ground truth, so those masks equal the unshifted one; the camera
    moves it. (A distractor once made MuJoCo's segmentation render fail: its scene geom kept a
    stale segid.)"""
    env.reset(scene)
    plain = env.observe_with_mask()[1]
    assert plain.max() > 0
    for name in SHIFTS:
        env.reset(Scene(scene.base, scene.index, name))
        mask = env.observe_with_mask()[1]
        if name == "camera":
            assert (mask != plain).mean() > 0.005
        else:
            np.testing.assert_array_equal(mask, plain, err_msg=name)


def test_distractors_keep_their_distance_on_the_table(env):
    for k in range(6):
        env.reset(Scene(2002, k, "distractors"))
        placed = env.shifter().active.distractors
        assert 1 <= len(placed) <= 3
        xy = np.array([d.pos[:2] for d in placed])
        gaps = np.linalg.norm(env.task_xy()[:, None] - xy[None], axis=2)
        assert gaps.min() >= MIN_GAP_M
        if len(xy) > 1:
            between = np.linalg.norm(xy[:, None] - xy[None], axis=2)[np.triu_indices(len(xy), 1)]
            assert between.min() >= MIN_GAP_M


def test_camera_moves_the_objects_in_the_image_not_in_the_world(env):
    scene = Scene(2003, 0)
    picture(env, scene)
    before = gt_mask(env)
    picture(env, Scene(2003, 0, "camera"))
    after = gt_mask(env)
    assert (before != after).mean() > 0.005


def test_strength_zero_is_no_shift():
    env = RolloutEnv("sim_pickupcup", horizon=10, shift_strength=0.0)
    try:
        plain = picture(env, Scene(2000, 1))[0]
        for name in SHIFTS:
            np.testing.assert_array_equal(picture(env, Scene(2000, 1, name))[0], plain, err_msg=name)
    finally:
        env.close()


def test_unknown_shift_names_the_choices():
    assert parse_shifts("lighting, camera") == ("lighting", "camera")
    with pytest.raises(BuiltinError, match="unknown shift.*'fog'.*distractors, texture, lighting, camera"):
        parse_shifts("lighting,fog")
