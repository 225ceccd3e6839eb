import json

import gymnasium as gym
import numpy as np
import pytest
import zarr

from pipeline.builtin import mw_hammer
from pipeline.builtin.render import FreeCamera, project_points
from pipeline.builtin.writer import CONTACT_SHEET, GT_STORE, MARKER

pytestmark = pytest.mark.integration


def test_loads_offline_with_lerobot(hammer_ds):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("soft/mw_hammer", root=hammer_ds, video_backend="pyav")
    gt = zarr.open_group(str(hammer_ds / GT_STORE), mode="r")
    assert ds.num_episodes == 2
    assert len(ds) == gt["masks"].shape[0]
    item = ds[len(ds) - 1]
    assert tuple(item["observation.image"].shape) == (3, 224, 224)
    assert tuple(item["action"].shape) == (4,) and tuple(item["observation.state"].shape) == (4,)
    # the sidecar is indexed by the dataset's global frame index, episode by episode
    index = np.asarray(ds.hf_dataset["index"])
    assert np.array_equal(index, np.arange(len(ds)))
    assert np.array_equal(np.asarray(ds.hf_dataset["episode_index"]), gt["episode_index"][:])


def test_gt_masks_cover_every_listed_object(hammer_ds):
    gt = zarr.open_group(str(hammer_ds / GT_STORE), mode="r")
    masks = gt["masks"][:]
    assert masks.shape[1:] == (224, 224) and masks.dtype == np.uint8
    names = {int(k): v for k, v in gt.attrs["names"].items()}
    assert set(names.values()) == {"hammer", "nail_box", "gripper", "robot_arm"}
    present = set(np.unique(masks).tolist())
    assert set(names) | {0} == present
    # furniture is background: the table top fills the lower image centre, which is 0 there
    assert (masks[:, 200:, 90:130] == 0).mean() > 0.5
    # hammer, nail box and gripper each cover several 14-px patches in every frame
    for gid in (1, 2, 3):
        assert (masks == gid).sum(axis=(1, 2)).min() > 3 * 14 * 14, names[gid]


def test_hammer_mask_centroid_follows_projected_body(hammer_ds):
    gt = zarr.open_group(str(hammer_ds / GT_STORE), mode="r")
    masks = gt["masks"][:]
    pos = gt["hammer_pos"][:]
    cam = FreeCamera(**{k: v for k, v in gt.attrs["camera"].items() if k != "fovy"})
    proj = project_points(cam, pos, 224, 224, fovy=gt.attrs["camera"]["fovy"])
    rows, cols = np.mgrid[:224, :224]
    hm = masks == 1
    area = hm.sum(axis=(1, 2))
    cent = np.stack([(hm * rows).sum((1, 2)) / area, (hm * cols).sum((1, 2)) / area], axis=1)
    moved = np.linalg.norm(proj - proj[0], axis=1)
    assert moved.max() > 20  # the hammer is carried across the image
    for axis in (0, 1):
        assert np.corrcoef(cent[:, axis], proj[:, axis])[0, 1] > 0.9
    # the body origin (handle centre) projects onto or next to the hammer's pixels
    r, c = np.clip(np.round(proj).astype(int), 0, 223).T
    near = [hm[i, max(r[i] - 6, 0) : r[i] + 7, max(c[i] - 6, 0) : c[i] + 7].any() for i in range(len(hm))]
    assert np.mean(near) > 0.9


def test_expert_success_rate_and_contact_sheet(hammer_ds):
    info = json.loads((hammer_ds / MARKER).read_text())
    assert info["success_rate"] >= 0.9
    assert info["episodes"] == 2
    assert (hammer_ds / CONTACT_SHEET).stat().st_size > 10_000


def test_generation_is_deterministic_and_cached(hammer_ds, builtin_root):
    from pipeline.builtin import generate

    sim = mw_hammer.Simulator()
    try:
        item = mw_hammer.rollout(sim, seed=0, episode=0)
    finally:
        sim.close()
    gt = zarr.open_group(str(hammer_ds / GT_STORE), mode="r")
    n0 = int((gt["episode_index"][:] == 0).sum())
    assert item.success and len(item.masks) == n0
    assert np.array_equal(item.masks, gt["masks"][:n0])
    before = (hammer_ds / MARKER).stat().st_mtime_ns
    assert generate("mw_hammer", hammer_ds, episodes=2, seed=0, progress=False) == hammer_ds
    assert (hammer_ds / MARKER).stat().st_mtime_ns == before  # reused, not regenerated


def test_make_env_rolls_out_the_expert():
    from metaworld.policies import SawyerHammerV3Policy

    env = mw_hammer.make_env(seed=3)
    try:
        assert isinstance(env, gym.Env)
        obs, info = env.reset(seed=3)
        assert obs["observation.image"].shape == (224, 224, 3) and obs["observation.image"].dtype == np.uint8
        assert env.observation_space.contains(obs)
        policy = SawyerHammerV3Policy()
        raw = info["raw_obs"]
        for _ in range(mw_hammer.MAX_STEPS):
            obs, _, terminated, truncated, info = env.step(policy.get_action(raw))
            raw = info["raw_obs"]
            if terminated or truncated:
                break
        assert terminated and info["is_success"]
    finally:
        env.close()


def test_training_frames_are_bit_identical_to_the_simulator_renders(hammer_ds):
    """Frames are stored losslessly: what a policy trains on is what the simulator renders at rollout."""
    from pipeline.sources import make_source

    marker = json.loads((hammer_ds / MARKER).read_text())
    assert marker["frame_format"] == "png"
    src = make_source("lerobot", {"root": str(hammer_ds)})
    index = src.scan()
    stored = src.read(0, int(index.episode_bounds()[1][0]))
    sim = mw_hammer.Simulator()
    try:
        attempt = 0
        while not (item := mw_hammer.rollout(sim, 0, attempt)).success:  # dataset episode 0
            attempt += 1
    finally:
        sim.close()
    assert stored["image"].shape == item.images.shape
    assert np.array_equal(stored["image"], item.images)
    assert np.array_equal(stored["action"], item.actions)
    gt = zarr.open_group(str(hammer_ds / GT_STORE), mode="r")
    assert np.array_equal(gt["object_state"][: len(item.images)], item.extra["object_state"])
