"""Every source through `soft features --only ingest`, compared frame for frame with the store of a LeRobot
copy of the same episodes: MCAP files, ROS 2 bags in MCAP and sqlite3 storage, an RLBench task folder,
and the built-in mw_hammer_mcap against mw_hammer.

Each LeRobot copy is written with lerobot's own writer from values derived here by hand from the way the
fixture recorded the episodes (frame k's image, the command sent for it, the joint sample nearest it),
so a store must match both the copy's store and those values.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
from cli_support import (
    FRAME_ARRAYS,
    Episode,
    Result,
    assert_same_arrays,
    features_argv,
    lerobot_entry,
    read_store,
    store_attrs,
    write_lerobot_copy,
)
from fixtures_data import (
    BAG_FRAME_PERIOD_NS,
    BAG_JOINT_PERIOD_NS,
    RLB_CUP_HANDLE,
    RLB_DISTRACTOR_HANDLE,
    T0_NS,
    bag_joint_jitter,
    bag_joint_position,
    expected_action,
    expected_frame,
    expected_state,
    make_protobuf_mcap,
    make_rlbench_task,
    make_ros2_bag,
    make_ros2_mcap,
    make_rosbags_bag,
    rlb_gripper_open,
    rlb_handles,
    rlb_joints,
)

FRAMES, EPISODES, SIZE = 6, 2, (32, 32)
# keep the source's pixels (no resize); 4-frame chunks, so one chunk spans both episodes
INGEST = ("ingest.size=none", "run.chunk_frames=4")
ROS2_TOPICS = (
    'image_topic = "/camera/image_raw"\naction_topic = "/arm/command"\nstate_topic = "/joint_states"\n'
)


@pytest.fixture(scope="module")
def reg(tmp_path_factory):
    """A registry dir on SOFT_DATASETS for the module; returns add(name, body)."""
    d = tmp_path_factory.mktemp("registry")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(d))

        def add(name: str, body: str) -> str:
            (d / f"{name}.toml").write_text(body)
            return name

        yield add


@pytest.fixture(scope="module")
def ingest(reg, tmp_path_factory):
    """ingest(dataset, *sets) -> store: `soft features --only ingest` through main(), once per argv."""
    from pipeline.cli import main

    done: dict[tuple, object] = {}

    def run(dataset: str, *sets: str):
        key = (dataset, *sets)
        if key not in done:
            store = tmp_path_factory.mktemp("stores") / f"{dataset}.zarr"
            argv = features_argv(dataset, store, "--only", "ingest", "--no-report", sets=[*INGEST, *sets])
            assert main(argv) == 0
            done[key] = store
        return done[key]

    return run


def expected_episodes() -> list[Episode]:
    """fixtures_data's expected_* values: what make_ros2_mcap, make_ros2_bag and make_protobuf_mcap record."""
    return [
        Episode(
            images=np.stack([expected_frame(e, k, SIZE) for k in range(FRAMES)]),
            actions=np.stack([expected_action(e, k) for k in range(FRAMES)]),
            states=np.stack([expected_state(e, k) for k in range(FRAMES)]),
        )
        for e in range(EPISODES)
    ]


@pytest.fixture(scope="module")
def expected_copy(reg, ingest, tmp_path_factory):
    """The store of the LeRobot copy of `expected_episodes`."""
    root = write_lerobot_copy(tmp_path_factory.mktemp("copy") / "expected", expected_episodes(), fps=10)
    return ingest(reg("copy_expected", lerobot_entry(root)))


def assert_matches_copy(store, copy_store, episodes: list[Episode], extra=()) -> None:
    names = (*FRAME_ARRAYS, "frames/timestamp", "episodes/from", "episodes/to", *extra)
    got, want = read_store(store, names), read_store(copy_store, names)
    assert_same_arrays(got, want, names[:5])
    np.testing.assert_allclose(got["frames/timestamp"], want["frames/timestamp"], atol=1e-6)
    assert_same_arrays(got, want, names[6:])
    # and both hold the values the episodes were recorded with
    np.testing.assert_array_equal(got["frames/image"], np.concatenate([e.images for e in episodes]))
    np.testing.assert_array_equal(got["frames/action"], np.concatenate([e.actions for e in episodes]))
    np.testing.assert_array_equal(got["frames/state"], np.concatenate([e.states for e in episodes]))
    lengths = [len(e.images) for e in episodes]
    np.testing.assert_array_equal(got["frames/episode_index"], np.repeat(np.arange(len(episodes)), lengths))
    np.testing.assert_array_equal(got["frames/frame_index"], np.concatenate([np.arange(n) for n in lengths]))


# ---- MCAP files and ROS 2 bags whose topics carry fixtures_data's expected_* values ----------------------


def _ros2_mcap_files(d):
    for e in range(EPISODES):
        make_ros2_mcap(d / f"episode_{e}.mcap", frames=FRAMES, size=SIZE, episode=e)
    return ROS2_TOPICS


def _ros2_bags(d):  # `ros2 bag record -s mcap`: metadata.yaml and two split files per bag
    for e in range(EPISODES):
        make_ros2_bag(d / f"bag_{e}", frames=FRAMES, size=SIZE, episode=e, splits=2)
    return ROS2_TOPICS


def _foxglove_mcap_files(d):  # foxglove.RawImage frames, foxglove.JointStates action and state
    for e in range(EPISODES):
        make_protobuf_mcap(d / f"episode_{e}.mcap", frames=FRAMES, size=SIZE, episode=e, image="raw")
    return 'image_topic = "/camera/image"\naction_topic = "/action"\nstate_topic = "/state"\n'


@pytest.mark.parametrize(
    "make",
    [_ros2_mcap_files, _ros2_bags, _foxglove_mcap_files],
    ids=["ros2_mcap", "ros2_bag_mcap", "foxglove"],
)
def test_mcap_sources_equal_the_lerobot_copy(reg, ingest, expected_copy, tmp_path, make):
    d = tmp_path / "recordings"
    d.mkdir()
    topics = make(d)
    name = reg(f"src_{make.__name__.strip('_')}", f'kind = "mcap"\npath = "{d}"\n{topics}')
    store = ingest(name)
    assert_matches_copy(store, expected_copy, expected_episodes())
    attrs = store_attrs(store)
    assert attrs["dropped_frames"] == 0 and attrs["skipped"] == []
    assert attrs["config"]["dataset"]["kind"] == "mcap"


# ---- ROS 2 bags written by rosbags, in sqlite3 and MCAP storage --------------------------------------


def bag_episodes() -> list[Episode]:
    """What make_rosbags_bag records, derived from its timing: frame k is stamped T0 + k * 100 ms; its
    command (expected_action) is the next /cmd message; its state the joint sample whose stamp is
    nearest, sample 5k (joint samples every 20 ms, 0-2 ms of jitter)."""
    h, w = SIZE
    out = []
    for e in range(EPISODES):
        stamps = [T0_NS + 5 * k * BAG_JOINT_PERIOD_NS + bag_joint_jitter(5 * k) for k in range(FRAMES)]
        assert all(abs(s - (T0_NS + k * BAG_FRAME_PERIOD_NS)) <= 2_000_000 for k, s in enumerate(stamps))
        out.append(
            Episode(
                images=np.stack([expected_frame(e, k, (h, w)) for k in range(FRAMES)]),
                actions=np.stack([expected_action(e, k) for k in range(FRAMES)]),
                states=np.stack([bag_joint_position(s) for s in stamps]).astype(np.float32),
            )
        )
    return out


@pytest.fixture(scope="module")
def bag_copy(reg, ingest, tmp_path_factory):
    root = write_lerobot_copy(tmp_path_factory.mktemp("copy") / "bags", bag_episodes(), fps=10)
    return ingest(reg("copy_bags", lerobot_entry(root)))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbags_bags_equal_the_lerobot_copy(reg, ingest, bag_copy, tmp_path, storage):
    d = tmp_path / "bags"
    for e in range(EPISODES):
        bag = make_rosbags_bag(d / f"bag_{e}", frames=FRAMES, size=SIZE, storage=storage, episode=e)
        assert any(bag.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
    body = f'kind = "mcap"\npath = "{d}"\naction_topic = "/cmd"\nstate_topic = "/joint_states"\n'
    store = ingest(reg(f"rosbags_{storage}", body))
    assert_matches_copy(store, bag_copy, bag_episodes())


# ---- an RLBench task folder, through the shipped rlb_pickupcup entry -----------------------------------

RLB_FRAMES = 5


def rlbench_episodes() -> list[Episode]:
    """make_rlbench_task's values: state = joints + gripper_open; action = the next step's (the last step
    holds its own); masks: the cup 1, the distractor 2, the table background 0."""
    out = []
    for e in range(EPISODES):
        state = np.stack([np.append(rlb_joints(e, k), rlb_gripper_open(k)) for k in range(RLB_FRAMES)])
        nxt = [min(k + 1, RLB_FRAMES - 1) for k in range(RLB_FRAMES)]
        handles = np.stack([rlb_handles(e, k, SIZE) for k in range(RLB_FRAMES)])
        out.append(
            Episode(
                images=np.stack([expected_frame(e, k, SIZE) for k in range(RLB_FRAMES)]),
                actions=state[nxt].astype(np.float32),
                states=state.astype(np.float32),
                masks=np.select(
                    [handles == RLB_CUP_HANDLE, handles == RLB_DISTRACTOR_HANDLE], [1, 2], 0
                ).astype(np.uint8),
            )
        )
    return out


def test_rlbench_folder_equals_the_lerobot_copy(reg, ingest, tmp_path):
    task = make_rlbench_task(tmp_path / "pick_up_cup", variations=1, episodes=EPISODES, frames=RLB_FRAMES)
    # the documented command: make features DATASET=rlb_pickupcup ARGS="--set dataset.root=<task folder>"
    store = ingest("rlb_pickupcup", f"dataset.root={task}")
    names = {1: f"handle {RLB_CUP_HANDLE}", 2: f"handle {RLB_DISTRACTOR_HANDLE}"}
    episodes = rlbench_episodes()
    root = write_lerobot_copy(tmp_path / "copy", episodes, fps=20, gt_names=names)  # RLBench steps at 20 Hz
    copy = ingest(reg("copy_rlbench", lerobot_entry(root)))
    assert_matches_copy(store, copy, episodes, extra=("ground_truth/masks",))
    np.testing.assert_array_equal(
        read_store(store, ["ground_truth/masks"])["ground_truth/masks"],
        np.concatenate([e.masks for e in episodes]),
    )
    for s in (store, copy):
        assert store_attrs(s)["ground_truth_names"] == {str(k): v for k, v in names.items()}
    assert store_attrs(store)["config"]["dataset"]["root"] == str(task)


# ---- `make features DATASET=mw_hammer_mcap` against `make features DATASET=mw_hammer` --------------------


@pytest.fixture(scope="module")
def hammer_stores(builtin_root, hammer_ds, tmp_path_factory) -> dict[str, Path]:
    """Both built-in datasets through `soft features --set episodes=2 --only ingest`, with the shipped
    entries unchanged, run from a working directory whose data/datasets/ holds the session's generated
    datasets (test_mw_hammer_mcap.py generates the same ones): the command a user types, the default
    store under data/stores/."""
    from pipeline.builtin import generate
    from pipeline.cli import main

    mcap_ds = generate("mw_hammer_mcap", builtin_root / "mw_hammer_mcap", episodes=2, seed=0, progress=False)
    cwd = tmp_path_factory.mktemp("user")
    (cwd / "data" / "datasets").mkdir(parents=True)
    (cwd / "data" / "datasets" / "mw_hammer").symlink_to(hammer_ds)
    (cwd / "data" / "datasets" / "mw_hammer_mcap").symlink_to(mcap_ds)
    stores = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        mp.delenv("SOFT_DATASETS", raising=False)
        for name in ("mw_hammer", "mw_hammer_mcap"):
            out = io.StringIO()
            argv = ["features", "--dataset", name, "--set", "episodes=2", "--only", "ingest"]
            with contextlib.redirect_stdout(out):
                assert main([*argv, "--no-progress", "--no-report"]) == 0
            assert Result(0, out.getvalue(), "").table()["ingest"][0] == "new"
            stores[name] = cwd / "data" / "stores" / f"{name}.zarr"
    return stores


@pytest.mark.integration  # real MuJoCo renders (generated once per session, shared with tests/builtin)
def test_builtin_mw_hammer_mcap_equals_mw_hammer(hammer_stores):
    names = (*FRAME_ARRAYS, "episodes/from", "episodes/to")
    lr, mc = read_store(hammer_stores["mw_hammer"], names), read_store(hammer_stores["mw_hammer_mcap"], names)
    assert_same_arrays(mc, lr, names)
    assert lr["frames/image"].shape[1:] == (224, 224, 3) and lr["frames/action"].shape[1] == 4
    np.testing.assert_array_equal(lr["episodes/from"], [0, lr["episodes/to"][0]])
    assert store_attrs(hammer_stores["mw_hammer_mcap"])["dataset"] == "mw_hammer_mcap"


@pytest.mark.integration
def test_builtin_mw_hammer_mcap_has_mw_hammers_ground_truth(hammer_stores):
    lr = read_store(hammer_stores["mw_hammer"], ["ground_truth/masks"])
    assert lr["ground_truth/masks"].any()
    assert_same_arrays(read_store(hammer_stores["mw_hammer_mcap"], ["ground_truth/masks"]), lr)
