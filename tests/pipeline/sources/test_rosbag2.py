"""ROS 2 bags written by an independent writer (`rosbags`): sqlite3 and MCAP storage, zstd per file and
per message, header stamps that differ from log times, commands just after frames, jittered joint states.

Every test asserts the exact pairing of each frame with its action and state.
"""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_data import (
    BAG_CAPTURE_TO_LOG_NS,
    BAG_COMMAND_AFTER_NS,
    BAG_JOINT_LOG_DELAY_NS,
    BAG_JOINT_PERIOD_NS,
    T0_NS,
    bag_joint_jitter,
    bag_joint_position,
    expected_action,
    expected_frame,
    make_ros2_mcap,
    make_rosbags_bag,
)

from pipeline.sources import SourceError, make_source
from pipeline.sources.mcap import McapSource

FRAMES = 10
TOPICS = {"action_topic": "/cmd", "state_topic": "/joint_states"}


def _joint_stamp(j: int) -> int:
    return T0_NS + j * BAG_JOINT_PERIOD_NS + bag_joint_jitter(j)


def _actions(ks) -> np.ndarray:
    return np.stack([expected_action(0, k) for k in ks]).astype(np.float32)


@pytest.mark.parametrize("compression", [None, "file", "message"])
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_defaults_pair_each_frame_with_its_command_and_nearest_state(tmp_path, storage, compression):
    bag = make_rosbags_bag(tmp_path / "bag", frames=FRAMES, storage=storage, compression=compression)
    src = McapSource(bag, **TOPICS)
    ix = src.scan()
    assert ix.n_frames == FRAMES and ix.dropped_frames == 0  # no frame lost to "the next message"
    assert ix.fps == pytest.approx(10.0) and ix.action_dim == 4 and ix.state_dim == 3
    d = src.read(0, FRAMES)
    for k in range(FRAMES):
        np.testing.assert_array_equal(d["image"][k], expected_frame(0, k, (24, 32)))
    # the command issued in response to frame k, not the one before it
    np.testing.assert_array_equal(d["action"], _actions(range(FRAMES)))
    # the joint sample whose stamp is nearest the frame's header stamp: sample 5k (0-2 ms jitter)
    want = np.stack([bag_joint_position(_joint_stamp(5 * k)) for k in range(FRAMES)]).astype(np.float32)
    np.testing.assert_array_equal(d["state"], want)
    np.testing.assert_allclose(d["timestamp"], np.arange(FRAMES) * 0.1, atol=1e-12)  # header stamps
    offsets = src.pairing_offsets()
    assert set(offsets["action (/cmd, next)"].tolist()) == {BAG_CAPTURE_TO_LOG_NS + BAG_COMMAND_AFTER_NS}


def test_previous_rule_shows_the_off_by_one_it_causes(tmp_path):
    bag = make_rosbags_bag(tmp_path / "bag", frames=FRAMES)
    src = McapSource(bag, **TOPICS, action_align="previous", time_base="log", tolerance_s=0.11)
    d = src.read(0, src.scan().n_frames)
    assert src.scan().dropped_frames == 1  # frame 0 has no command before it
    np.testing.assert_array_equal(d["action"], _actions(range(FRAMES - 1)))  # frame k gets command k-1


def test_interpolated_state_is_the_state_at_the_frame_stamp(tmp_path):
    bag = make_rosbags_bag(tmp_path / "bag", frames=FRAMES, storage="mcap", compression="message")
    d = McapSource(bag, **TOPICS, state_align="interpolate").read(0, FRAMES)
    want = np.stack([bag_joint_position(T0_NS + k * 100_000_000) for k in range(FRAMES)])
    np.testing.assert_allclose(d["state"], want, atol=1e-6)


def test_log_time_base_pairs_by_log_times(tmp_path):
    bag = make_rosbags_bag(tmp_path / "bag", frames=FRAMES)
    src = McapSource(bag, **TOPICS, time_base="log")
    d = src.read(0, FRAMES)
    # frames logged at stamp + 15 ms, joint samples at stamp + 1 ms: the nearest is sample 5k + 1
    want = np.stack([bag_joint_position(_joint_stamp(5 * k + 1)) for k in range(FRAMES)]).astype(np.float32)
    np.testing.assert_array_equal(d["state"], want)
    np.testing.assert_array_equal(d["action"], _actions(range(FRAMES)))
    offsets = src.pairing_offsets()["state (/joint_states, nearest)"]
    expect = [
        _joint_stamp(5 * k + 1) + BAG_JOINT_LOG_DELAY_NS - (T0_NS + k * 100_000_000 + BAG_CAPTURE_TO_LOG_NS)
        for k in range(FRAMES)
    ]
    assert offsets.tolist() == expect


@pytest.mark.parametrize(("how", "storage"), [("next", "sqlite3"), ("delta", "mcap")])
def test_action_derived_from_the_state_stream(tmp_path, how, storage):
    bag = make_rosbags_bag(tmp_path / "bag", frames=FRAMES, storage=storage, with_command=False)
    src = make_source(
        "mcap", {"path": str(bag), "state_topic": "/joint_states", "action_from_state": how}, "raise"
    )
    ix = src.scan()
    assert ix.n_frames == FRAMES and ix.action_dim == 3
    d = src.read(0, FRAMES)
    # from what the bag holds: frame k's state is joint sample 5k (the one nearest its stamp), so the
    # derived action of frame k is sample 5(k+1)'s position (or the step to it); the last frame holds still
    states = [bag_joint_position(_joint_stamp(5 * k)) for k in range(FRAMES)]
    np.testing.assert_array_equal(d["state"], np.stack(states).astype(np.float32))
    targets = states[1:] + states[-1:]
    want = [t if how == "next" else t - s for s, t in zip(states, targets)]
    np.testing.assert_allclose(d["action"], np.stack(want), rtol=0, atol=1e-6)
    if how == "delta":  # 100 ms plus the jitter difference, along (1, 2, -1)
        dt = [(_joint_stamp(5 * k + 5) - _joint_stamp(5 * k)) / 1e9 for k in range(FRAMES - 1)]
        np.testing.assert_allclose(d["action"][:-1], np.outer(dt, [1, 2, -1]), atol=1e-6)
    np.testing.assert_array_equal(d["action"][-1], want[-1].astype(np.float32))


def test_compressed_png_frames_from_sqlite3(tmp_path):
    bag = make_rosbags_bag(
        tmp_path / "bag", frames=4, storage="sqlite3", compression="file", image="compressed"
    )
    d = McapSource(bag, **TOPICS).read(0, 4)
    for k in range(4):
        np.testing.assert_array_equal(d["image"][k], expected_frame(0, k, (24, 32)))


def test_a_bag_stays_open_between_reads(tmp_path, monkeypatch):
    """Chunk after chunk, a thread reads a bag through one open reader, and the frames are the same."""
    import pipeline.sources.mcap as mcap_module

    bag = make_rosbags_bag(tmp_path / "bag", frames=FRAMES, storage="sqlite3")
    whole = McapSource(bag, **TOPICS).read(0, FRAMES)["image"]
    src = McapSource(bag, **TOPICS)
    src.scan()
    opened = []
    real = mcap_module._bag_reader
    monkeypatch.setattr(mcap_module, "_bag_reader", lambda path: opened.append(path) or real(path))
    chunks = [src.read(a, min(a + 3, FRAMES))["image"] for a in range(0, FRAMES, 3)]
    np.testing.assert_array_equal(np.concatenate(chunks), whole)
    assert len(opened) == 1


def test_directory_of_bags_in_both_storages(tmp_path):
    make_rosbags_bag(tmp_path / "eps" / "a", frames=6, storage="sqlite3", episode=0)
    make_rosbags_bag(tmp_path / "eps" / "b", frames=4, storage="mcap", compression="file", episode=1)
    src = McapSource(tmp_path / "eps", **TOPICS)
    assert [(e.index, e.length) for e in src.scan().episodes] == [(0, 6), (1, 4)]
    d = src.read(4, 8)
    assert d["episode_index"].tolist() == [0, 0, 1, 1]
    np.testing.assert_array_equal(d["image"][2], expected_frame(1, 0, (24, 32)))
    np.testing.assert_array_equal(d["action"][3], expected_action(1, 1).astype(np.float32))


# ---- bad input -------------------------------------------------------------------------------


def test_db3_without_an_image_topic_lists_its_topics(tmp_path):
    bag = make_rosbags_bag(tmp_path / "bag", frames=3)
    from rosbags.rosbag2 import Reader, Writer

    out = tmp_path / "noimg"
    with Reader(bag) as r, Writer(out, version=9) as w:
        conns = {
            c.id: w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest)
            for c in r.connections
            if c.topic != "/camera/image_raw"
        }
        for c, t, raw in r.messages(connections=[c for c in r.connections if c.id in conns]):
            w.write(conns[c.id], t, raw)
    with pytest.raises(SourceError, match=r"noimg: no image topic.*/cmd \(std_msgs/msg/Float64MultiArray\)"):
        McapSource(out).scan()


def test_corrupt_db3_names_the_bag_and_keeps_other_episodes(tmp_path):
    make_rosbags_bag(tmp_path / "eps" / "a", frames=4)
    bad = make_rosbags_bag(tmp_path / "eps" / "b", frames=4)
    db = next(bad.glob("*.db3"))
    db.write_bytes(b"not a database" * 100)
    with pytest.raises(SourceError, match=r"eps/b"):
        McapSource(tmp_path / "eps", **TOPICS).scan()
    ix = McapSource(tmp_path / "eps", **TOPICS, on_error="skip").scan()
    assert [e.length for e in ix.episodes] == [4] and "(b)" in ix.skipped[0]


def test_bad_rules_are_refused():
    with pytest.raises(SourceError, match="unknown alignment rule 'latest'"):
        McapSource("x.mcap", action_align="latest")
    with pytest.raises(SourceError, match="time_base 'wall'"):
        McapSource("x.mcap", time_base="wall")
    with pytest.raises(SourceError, match="leave action_topic unset"):
        McapSource("x.mcap", action_topic="/cmd", state_topic="/js", action_from_state="next")


def test_header_stamps_on_another_clock_are_refused_with_the_fix(tmp_path):
    """Images stamped by sim time (near 0) while the command has only log times (epoch)."""
    path = make_ros2_mcap(tmp_path / "sim.mcap", frames=6, capture_lag_ns=T0_NS - 1_000_000)
    kw = {"action_topic": "/arm/command", "state_topic": "/joint_states"}
    with pytest.raises(
        SourceError, match=r"header stamps of '/camera/image_raw' are \+1\.7\d*e\+09 s .*time_base = 'log'"
    ):
        McapSource(path, **kw).scan()
    assert McapSource(path, **kw, time_base="log").scan().n_frames == 6
