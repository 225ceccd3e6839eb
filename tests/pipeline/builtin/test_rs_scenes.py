"""rs_scenes: robosuite Panda tasks with GT from MuJoCo's segmentation, upright and aligned."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from pipeline.builtin import BuiltinError, generate, rs_scenes
from pipeline.builtin.writer import CONTACT_SHEET, GT_STORE, MARKER, read_marker

FRAMES = 8


def test_unknown_task_names_the_known_ones(tmp_path):
    with pytest.raises(BuiltinError, match="unknown task 'Lfit'") as e:
        generate("rs_scenes", tmp_path / "ds", task="Lfit", episodes=1, progress=False)
    for task in ("Lift", "Stack", "PickPlaceCan", "NutAssemblySquare", "Door"):
        assert task in str(e.value)
    assert not (tmp_path / "ds").exists()


def test_gt_names_follow_the_builtin_convention():
    assert rs_scenes.gt_names("Lift") == {1: "gripper", 2: "robot_arm", 3: "cube"}
    assert rs_scenes.gt_names("Stack") == {1: "gripper", 2: "robot_arm", 3: "cubeA", 4: "cubeB"}
    assert rs_scenes.resolve_camera("Door", "default") == "sideview"
    assert rs_scenes.resolve_camera("Lift", "frontview") == "frontview"


def test_project_uses_mujoco_camera_axes():
    # a camera at the origin looking down -z (identity orientation): +y is image up, +x image right
    px = rs_scenes.project(np.array([[0, 0, -1], [0, 0.1, -1], [0.1, 0, -1]]), np.zeros(3), np.eye(3), 90.0)
    assert np.allclose(px[0], (112, 112))
    assert px[1][0] < 112 and np.isclose(px[1][1], 112)  # above the centre: a smaller row
    assert px[2][1] > 112 and np.isclose(px[2][0], 112)


@pytest.fixture(scope="module")
def lift_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("rs") / "lift"
    return generate("rs_scenes", root, task="Lift", frames=FRAMES, episodes=1, seed=0, progress=False)


@pytest.mark.integration
def test_lift_dataset_is_lerobot_with_gt_sidecar(lift_ds):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    marker = read_marker(lift_ds)
    assert marker["options"] == {
        "task": "Lift",
        "camera": "agentview",
        "frames": FRAMES,
        "episodes": 1,
        "seed": 0,
    }
    assert marker["frames"] == FRAMES and (lift_ds / CONTACT_SHEET).is_file() and (lift_ds / MARKER).is_file()
    ds = LeRobotDataset("soft/rs_scenes", root=lift_ds, video_backend="pyav")
    assert len(ds) == FRAMES
    item = ds[0]
    assert tuple(item["observation.image"].shape) == (3, 224, 224)
    assert tuple(item["action"].shape) == (7,) and tuple(item["observation.state"].shape) == (9,)
    states = np.stack([np.asarray(ds[i]["observation.state"]) for i in range(FRAMES)])
    assert np.linalg.norm(states[-1, :3] - states[0, :3]) > 0.05  # the arm moves over the episode


@pytest.mark.integration
def test_lift_masks_have_gripper_arm_and_cube(lift_ds):
    gt = zarr.open_group(str(lift_ds / GT_STORE), mode="r")
    masks = gt["masks"][:]
    assert masks.shape == (FRAMES, 224, 224) and masks.dtype == np.uint8
    assert gt.attrs["names"] == {"1": "gripper", "2": "robot_arm", "3": "cube"}
    assert set(np.unique(masks).tolist()) == {0, 1, 2, 3}
    counts = np.stack([(masks == k).sum(axis=(1, 2)) for k in range(4)], axis=1)
    assert (counts[:, 0] > 0.6 * 224 * 224).all()  # table, floor, walls, pedestal: background
    assert (counts[:, 1] > 500).all()  # the gripper is in view all along
    assert counts[:, 2].max() > 1000  # the arm comes into view as it reaches down
    assert ((counts[:, 3] > 100) & (counts[:, 3] < 3000)).all()  # a 4 cm cube at agentview's distance


@pytest.mark.integration
def test_cube_mask_is_where_the_cube_projects_and_image_is_not_flipped(lift_ds):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    gt = zarr.open_group(str(lift_ds / GT_STORE), mode="r")
    masks = gt["masks"][:]
    cube = gt["object_pos"][:, 0]
    ds = LeRobotDataset("soft/rs_scenes", root=lift_ds, video_backend="pyav")
    for f in range(FRAMES):
        # the cube's centre, projected with the camera's pose, lands inside its GT pixels
        row, col = rs_scenes.project(
            cube[f], gt["camera_pos"][f], gt["camera_xmat"][f], gt["camera_fovy"][f]
        )[0]
        assert masks[f, round(row), round(col)] == 3, f
        # the stored image agrees with the mask: the cube's pixels are red, the same place flipped is not
        img = (np.asarray(ds[f]["observation.image"]).transpose(1, 2, 0) * 255).astype(np.float32)
        red = img[..., 0] - img[..., 1:].mean(-1)
        cube_px = masks[f] == 3
        assert red[cube_px].mean() > 40, f
        assert red[cube_px[::-1]].mean() < 10, f
        assert red[masks[f] == 0].mean() < 10, f
    # upright: the table (background under the cube) is below the wall-and-pedestal strip at the top
    assert (masks[:, -20:] == 0).all()


@pytest.mark.integration
def test_episodes_are_seeded_and_independent_of_order():
    sim = rs_scenes.Simulator("Stack", "agentview")
    try:
        a = rs_scenes.rollout(sim, 0, 1, 3)
        b = rs_scenes.rollout(sim, 0, 0, 3)
        c = rs_scenes.rollout(sim, 0, 1, 3)
        with pytest.raises(BuiltinError, match="no camera 'nocam'.*agentview"):
            rs_scenes.camera_id(sim.model, "Stack", "nocam")
    finally:
        sim.close()
    for key in ("images", "masks", "actions", "states"):
        assert np.array_equal(getattr(a, key), getattr(c, key)), key
    assert not np.allclose(a.extra["object_pos"][0], b.extra["object_pos"][0])  # another placement
    assert set(np.unique(a.masks).tolist()) == {0, 1, 2, 3, 4}  # both cubes are in view
