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
    for task in (
        "Lift",
        "Stack",
        "PickPlaceCan",
        "NutAssemblySquare",
        "Door",
        "TwoArmLift",
        "TwoArmPegInHole",
    ):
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


def test_project_scales_with_the_frame_size():
    pts = np.array([[0.05, 0.1, -1]])
    small = rs_scenes.project(pts, np.zeros(3), np.eye(3), 60.0)
    assert np.allclose(rs_scenes.project(pts, np.zeros(3), np.eye(3), 60.0, size=448), 2 * small)


def test_size_out_of_range_is_refused_before_robosuite_starts(tmp_path):
    with pytest.raises(BuiltinError, match="size .* must be in 32..2048, got 8"):
        generate("rs_scenes", tmp_path / "ds", task="Lift", size=8, episodes=1, progress=False)
    assert not (tmp_path / "ds").exists()


@pytest.mark.integration
def test_a_larger_frame_is_the_same_scene_at_more_pixels(tmp_path):
    """size=448 renders the 224 scene at twice the side: image, mask and projection agree."""
    big = generate("rs_scenes", tmp_path / "big", task="Lift", frames=2, episodes=1, size=448, progress=False)
    small = generate("rs_scenes", tmp_path / "small", task="Lift", frames=2, episodes=1, progress=False)
    assert read_marker(big)["options"]["size"] == 448 and "size" not in read_marker(small)["options"]
    gb = zarr.open_group(str(big / GT_STORE), mode="r")
    gs = zarr.open_group(str(small / GT_STORE), mode="r")
    mb, ms = gb["masks"][:], gs["masks"][:]
    assert mb.shape[1:] == (448, 448) and ms.shape[1:] == (224, 224)
    np.testing.assert_allclose(gb["object_pos"][:], gs["object_pos"][:], atol=1e-6)  # the same episode
    # the masks agree at 224 up to the edges: a 2x2 block's majority is the small frame's label
    agree = (mb[:, ::2, ::2] == ms).mean()
    assert agree > 0.95, agree
    for cube_id in (3,):
        assert 3.0 < (mb == cube_id).sum() / max((ms == cube_id).sum(), 1) < 5.0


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


# ---- two arms (issue 22, failure 4: look-alike instances must stay apart)

TWO_ARM_FRAMES = 10


def test_two_arm_tasks_number_each_robots_parts_then_the_objects():
    assert rs_scenes.gt_names("TwoArmLift") == {
        1: "gripper0",
        2: "robot_arm0",
        3: "gripper1",
        4: "robot_arm1",
        5: "pot",
    }
    # robosuite's peg-in-hole arms have no gripper: the hands hold the peg and the hole
    assert rs_scenes.gt_names("TwoArmPegInHole") == {1: "robot_arm0", 2: "robot_arm1", 3: "peg", 4: "hole"}
    assert len(rs_scenes.state_names("TwoArmLift")) == 18 and len(rs_scenes.action_names("TwoArmLift")) == 14
    assert len(rs_scenes.state_names("TwoArmPegInHole")) == 14
    assert rs_scenes.action_names("TwoArmPegInHole")[6] == "robot1_dx"
    assert rs_scenes.resolve_camera("TwoArmLift", "default") == "frontview"
    # the single-arm tasks keep their names, so their datasets stay as they were
    assert rs_scenes.state_names("Lift") == rs_scenes.STATE_NAMES
    assert rs_scenes.action_names("Door") == rs_scenes.ACTION_NAMES


def test_two_arm_action_is_in_each_robots_base_frame():
    # a base turned by +90 degrees about z (robosuite's opposed robot 0): its x axis is world +y
    turned = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # world <- base
    start, afters = np.zeros((2, 3)), np.zeros((2, 3))
    goals = np.array([[0.0, 0.01, -0.1], [0.0, 0.01, -0.1]])
    # t=0: both sways are 0; arm 0 heads above its goal (1 cm along world y), arm 1 has not started
    a = rs_scenes.two_arm_action(0, 10, start, start, goals, afters, [turned, np.eye(3)], True)
    assert a.shape == (14,)
    assert np.allclose(a[:3], [0.12, 0.0, 0.0]) and a[6] == -1.0  # world +y is base +x; gripper open
    assert np.allclose(a[7:13], 0.0) and a[13] == -1.0  # arm 1 holds its start
    # pushed 1 cm off its start along world -y, arm 1 (unturned base) steers back along +y
    b = rs_scenes.two_arm_action(
        0, 10, start - [[0, 0, 0], [0, 0.01, 0]], start, goals, afters, [turned, np.eye(3)], True
    )
    assert np.allclose(b[7:10], [0.0, 0.12, 0.0])
    # without grippers each arm has 6 numbers
    assert rs_scenes.two_arm_action(0, 10, start, start, goals, afters, [turned, turned], False).shape == (
        12,
    )


@pytest.fixture(scope="module")
def peg_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("rs2") / "peg"
    return generate(
        "rs_scenes", root, task="TwoArmPegInHole", frames=TWO_ARM_FRAMES, episodes=1, seed=0, progress=False
    )


@pytest.mark.integration
def test_two_arm_dataset_is_lerobot_with_both_robots_state_and_action(peg_ds):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    marker = read_marker(peg_ds)
    assert marker["options"] == {
        "task": "TwoArmPegInHole",
        "camera": "frontview",
        "frames": TWO_ARM_FRAMES,
        "episodes": 1,
        "seed": 0,
    }
    ds = LeRobotDataset("soft/rs_scenes", root=peg_ds, video_backend="pyav")
    assert len(ds) == TWO_ARM_FRAMES
    assert tuple(ds[0]["observation.image"].shape) == (3, 224, 224)
    assert tuple(ds[0]["observation.state"].shape) == (14,) and tuple(ds[0]["action"].shape) == (12,)
    assert ds.meta.features["action"]["names"][:2] == ["robot0_dx", "robot0_dy"]


@pytest.mark.integration
def test_two_arm_masks_keep_each_arm_its_own_id_where_its_hand_projects(peg_ds):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    gt = zarr.open_group(str(peg_ds / GT_STORE), mode="r")
    masks = gt["masks"][:]
    names = {int(k): v for k, v in gt.attrs["names"].items()}
    assert names == rs_scenes.gt_names("TwoArmPegInHole")
    assert set(np.unique(masks).tolist()) == {0, *names}  # every named id is seen, no other
    arm0, arm1, peg, hole = 1, 2, 3, 4
    counts = np.stack([(masks == k).sum(axis=(1, 2)) for k in range(5)], axis=1)
    assert (counts[:, [arm0, arm1]] > 2000).all()  # both arms in full view, each its own id
    assert ((counts[:, peg] > 100) & (counts[:, peg] < 1000)).all() and (counts[:, hole] > 1000).all()
    cols = np.arange(224)
    for f in range(TWO_ARM_FRAMES):
        # robot 0 stands on the left of frontview's picture, robot 1 on the right
        c0, c1 = ((masks[f] == k).sum(0) @ cols / counts[f, k] for k in (arm0, arm1))
        assert c0 < 112 < c1, f
        # each hand projects onto its own arm or what it holds, never onto the other arm
        for hand, own in ((0, {arm0, peg}), (1, {arm1, hole})):
            row, col = rs_scenes.project(
                gt["hand_pos"][f, hand], gt["camera_pos"][f], gt["camera_xmat"][f], gt["camera_fovy"][f]
            )[0]
            r, c = round(row), round(col)
            window = set(np.unique(masks[f, r - 3 : r + 4, c - 3 : c + 4]).tolist())
            assert window & own and not window & ({arm0, arm1} - own), (f, hand, window)
    # the image agrees with the mask: Panda links are grey, the hole plate red, the peg green
    ds = LeRobotDataset("soft/rs_scenes", root=peg_ds, video_backend="pyav")
    for f in (0, TWO_ARM_FRAMES - 1):
        img = (np.asarray(ds[f]["observation.image"]).transpose(1, 2, 0) * 255).astype(np.float32)
        red = img[..., 0] - img[..., 1:].mean(-1)
        green = img[..., 1] - img[..., [0, 2]].mean(-1)
        chroma = img.max(-1) - img.min(-1)
        assert red[masks[f] == hole].mean() > 50 and green[masks[f] == peg].mean() > 15, f
        for arm in (arm0, arm1):
            # exactly grey where the mask says arm; the same place upside down is floor and pedestal
            assert chroma[masks[f] == arm].mean() < 1 and chroma[(masks[f] == arm)[::-1]].mean() > 3, (f, arm)


@pytest.mark.integration
def test_two_arms_move_independently(peg_ds):
    gt = zarr.open_group(str(peg_ds / GT_STORE), mode="r")
    hands = gt["hand_pos"][:]  # (F, 2, 3)
    path = hands - hands[:1]
    assert (np.linalg.norm(path[-1], axis=1) > 0.03).all()  # both hands travel
    assert np.linalg.norm(path[:, 0] - path[:, 1], axis=1).max() > 0.05  # along different paths
    steps = np.diff(hands, axis=0)
    # the second arm starts its script later: early on the first hand moves further
    early = TWO_ARM_FRAMES // 4
    assert (
        np.linalg.norm(steps[:early, 0], axis=-1).sum() > 2 * np.linalg.norm(steps[:early, 1], axis=-1).sum()
    )


@pytest.mark.integration
def test_two_arm_lift_keeps_both_grippers_apart_from_their_arms():
    sim = rs_scenes.Simulator("TwoArmLift", "frontview")
    try:
        item = rs_scenes.rollout(sim, 0, 0, 4)
    finally:
        sim.close()
    assert item.states.shape == (4, 18) and item.actions.shape == (4, 14)
    assert set(np.unique(item.masks).tolist()) == {0, 1, 2, 3, 4, 5}
    for f in range(4):
        for gripper, arm in ((1, 2), (3, 4)):
            g = np.argwhere(item.masks[f] == gripper)
            assert len(g) > 30, (f, gripper)
            # the gripper is at the arm's tip: its own arm borders it, the other arm is far off
            r, c = np.round(g.mean(0)).astype(int)
            window = set(np.unique(item.masks[f, r - 12 : r + 13, c - 12 : c + 13]).tolist())
            other = 4 if arm == 2 else 2
            assert arm in window and other not in window, (f, gripper, window)
