import gymnasium as gym
import numpy as np
import pytest
import zarr

from pipeline.builtin import generate, sim_pickupcup
from pipeline.builtin.writer import GT_STORE, read_marker

pytestmark = pytest.mark.integration


def test_is_a_gymnasium_env_and_the_expert_lifts_the_red_cup():
    env = sim_pickupcup.make_env(seed=0)
    try:
        assert isinstance(env, gym.Env)
        obs, _ = env.reset(seed=11)
        assert env.observation_space.contains(obs)
        z0 = env.cup_pos("distractor_cup")[2]
        for _ in range(env.max_steps):
            obs, reward, terminated, truncated, info = env.step(env.expert_action())
            if terminated or truncated:
                break
        assert terminated and info["is_success"] and reward == 1.0
        assert env.cup_pos("target_cup")[2] > env._cup_z0 + sim_pickupcup.LIFT_SUCCESS
        assert abs(env.cup_pos("distractor_cup")[2] - z0) < 0.01  # the distractor stays on the table
        # random actions do not lift the cup
        env.reset(seed=12)
        rng = np.random.default_rng(0)
        for _ in range(40):
            _, _, terminated, _, _ = env.step(rng.uniform(-1, 1, 4))
            assert not terminated
    finally:
        env.close()


def test_dataset_loads_with_gt_for_every_object(builtin_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = generate("sim_pickupcup", builtin_root / "pickupcup", episodes=3, seed=0, progress=False)
    info = read_marker(root)
    assert info["success_rate"] >= 0.9
    ds = LeRobotDataset("soft/sim_pickupcup", root=root, video_backend="pyav")
    gt = zarr.open_group(str(root / GT_STORE), mode="r")
    masks = gt["masks"][:]
    assert ds.num_episodes == 3 and len(ds) == len(masks)
    assert masks.shape[1:] == (224, 224)
    assert set(np.unique(masks).tolist()) == {0, *sim_pickupcup.GT_NAMES}
    # the target cup ends higher in the image than it started (it is lifted)
    ep = gt["episode_index"][:]
    rows = np.arange(224)[None, :, None]
    for e in range(3):
        m = masks[ep == e] == 1
        r = (m * rows).sum((1, 2)) / np.maximum(m.sum((1, 2)), 1)
        assert r[-1] < r[0] - 3
