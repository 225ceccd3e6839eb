import numpy as np
import pytest
import zarr

from pipeline.builtin import generate, shapestacks
from pipeline.builtin.writer import GT_STORE

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def stacks(builtin_root):
    return generate("shapestacks_sim", builtin_root / "shapestacks", images=60, seed=1, progress=False)


def test_loads_offline_one_episode_per_batch(stacks):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("soft/shapestacks_sim", root=stacks, video_backend="pyav")
    assert len(ds) == 60
    assert ds.num_episodes == 2  # 50 + 10 images
    assert tuple(ds[59]["observation.image"].shape) == (3, 224, 224)
    assert float(ds[0]["action"].abs().sum()) == 0.0


def test_every_present_shape_has_its_own_id(stacks):
    gt = zarr.open_group(str(stacks / GT_STORE), mode="r")
    masks, types, n = gt["masks"][:], gt["shape_type"][:], gt["n_shapes"][:]
    assert masks.shape == (60, 224, 224)
    assert n.min() >= 2 and n.max() <= 6 and len(np.unique(n)) > 2
    for f in range(len(masks)):
        ids = set(np.unique(masks[f]).tolist()) - {0}
        expected = {k + 1 for k in range(6) if types[f, k] > 0}
        assert ids <= expected
        assert len(expected - ids) <= 1, f"frame {f}: shapes {expected - ids} not visible"
        # spheres only on top of a stack
        top = n[f] - 1
        assert all(types[f, k] != 3 for k in range(top))
    assert set(np.unique(types[types > 0]).tolist()) == {1, 2, 3}


def test_scenes_vary_and_are_seeded():
    scene = shapestacks.Scene()
    try:
        a = shapestacks.render_batch(scene, seed=5, batch=0, n=2)
        b = shapestacks.render_batch(scene, seed=5, batch=0, n=2)
        c = shapestacks.render_batch(scene, seed=6, batch=0, n=2)
    finally:
        scene.close()
    assert np.array_equal(a.images, b.images) and np.array_equal(a.masks, b.masks)
    assert not np.array_equal(a.images, c.images)
    assert not np.array_equal(a.images[0], a.images[1])
