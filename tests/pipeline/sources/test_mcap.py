"""McapSource on real files written by mcap's protobuf writer and mcap-ros2-support's writer."""

from __future__ import annotations

import pickle
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fixtures_data import (
    expected_action,
    expected_frame,
    expected_state,
    make_json_mcap,
    make_protobuf_mcap,
    make_ros2_bag,
    make_ros2_mcap,
)

from pipeline.sources import SourceError, make_source
from pipeline.sources.mcap import McapSource


def _assert_frames(d, size, episode=0, exact=False, tol=12):
    for i, k in enumerate(d["frame_index"]):
        want = expected_frame(episode, int(k), size)
        err = np.abs(d["image"][i].astype(int) - want).max()
        assert err == 0 if exact else err <= tol, (i, k, err)


def test_protobuf_compressed_image_with_joint_states(tmp_path):
    path = make_protobuf_mcap(tmp_path / "a.mcap", frames=9, size=(24, 40))
    src = McapSource(path, action_topic="/action", state_topic="/state")
    ix = src.scan()
    assert ix.n_frames == 9 and ix.image_shape == (24, 40, 3) and ix.dropped_frames == 0
    assert ix.action_dim == 4 and ix.state_dim == 3 and ix.fps == pytest.approx(10.0)
    d = src.read(0, 9)
    assert d["image"].dtype == np.uint8 and d["action"].dtype == np.float32
    np.testing.assert_allclose(d["action"], np.stack([expected_action(0, k) for k in range(9)]))
    np.testing.assert_allclose(d["state"], np.stack([expected_state(0, k) for k in range(9)]))
    np.testing.assert_allclose(d["timestamp"], np.arange(9) / 10.0, atol=1e-9)
    _assert_frames(d, (24, 40))


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_protobuf_raw_image_encodings(tmp_path, encoding):
    path = make_protobuf_mcap(tmp_path / "r.mcap", frames=3, image="raw", raw_encoding=encoding)
    d = McapSource(path, action_topic="/action").read(0, 3)
    if encoding == "mono8":
        np.testing.assert_array_equal(d["image"][2], np.repeat(expected_frame(0, 2, (32, 32))[..., :1], 3, 2))
    else:
        _assert_frames(d, (32, 32), exact=True)
    assert d["state"].shape == (3, 0)


def test_unindexed_file_is_read_linearly(tmp_path):
    path = make_protobuf_mcap(tmp_path / "lin.mcap", frames=10, indexed=False)
    src = McapSource(path, action_topic="/action", state_topic="/state")
    assert src.scan().n_frames == 10
    chunks = [src.read(a, min(a + 3, 10)) for a in range(0, 10, 3)]
    np.testing.assert_array_equal(np.concatenate([c["frame_index"] for c in chunks]), np.arange(10))
    _assert_frames({k: np.concatenate([c[k] for c in chunks]) for k in ("image", "frame_index")}, (32, 32))
    back = src.read(2, 4)  # going back restarts the linear read
    np.testing.assert_array_equal(
        back["image"], chunks[0]["image"][2:3].tolist() + chunks[1]["image"][:1].tolist()
    )


def test_json_topics(tmp_path):
    src = make_source(
        "mcap",
        {"path": str(make_json_mcap(tmp_path / "j.mcap")), "action_topic": "/act", "state_topic": "/st"},
        "raise",
    )
    d = src.read(0, 6)
    np.testing.assert_allclose(d["action"][4], expected_action(0, 4))
    np.testing.assert_allclose(d["state"][5], expected_state(0, 5))


def test_ros2_topics_at_different_rates_and_alignment(tmp_path):
    path = make_ros2_mcap(tmp_path / "r2.mcap", frames=10, joint_hz=50, command_hz=20)
    src = McapSource(path, action_topic="/arm/command", state_topic="/joint_states", tolerance_s=0.02)
    ix = src.scan()
    assert ix.n_frames == 10 and ix.dropped_frames == 0 and ix.fps == pytest.approx(10.0)
    d = src.read(0, 10)
    _assert_frames(d, (32, 32), exact=True)  # rgb8 raw
    np.testing.assert_allclose(d["action"], np.stack([expected_action(0, k) for k in range(10)]))
    np.testing.assert_allclose(d["state"], np.stack([expected_state(0, k) for k in range(10)]))
    # Twist at 5 Hz: with a 50 ms tolerance, odd frames (100 ms after the last twist) are dropped
    tw = McapSource(path, action_topic="/cmd_vel", tolerance_s=0.05)
    ix = tw.scan()
    assert ix.n_frames == 5 and ix.dropped_frames == 5 and ix.action_dim == 6
    d = tw.read(0, 5)
    assert d["frame_index"].tolist() == [0, 1, 2, 3, 4]  # renumbered over kept frames
    np.testing.assert_allclose(d["action"][:, 0], [0, 2, 4, 6, 8])
    np.testing.assert_allclose(d["action"][:, 5], [0, -2, -4, -6, -8])
    np.testing.assert_allclose(np.diff(d["timestamp"]), 0.2, atol=1e-9)
    vel = McapSource(path, state_topic="/joint_states", state_field="velocity").scan()
    assert vel.state_dim == 3


def test_header_stamps_that_differ_from_log_times(tmp_path):
    """mcap-ros2-support's writer: images stamped 25 ms before they are logged (capture time)."""
    path = make_ros2_mcap(
        tmp_path / "lag.mcap", frames=8, joint_hz=50, command_hz=20, capture_lag_ns=25_000_000
    )
    kw = {"action_topic": "/arm/command", "state_topic": "/joint_states"}
    header = McapSource(path, **kw).read(0, 8)
    # by capture time, the nearest joint sample is the one 20 ms before frame k's log time: frame k-1's
    np.testing.assert_allclose(
        header["state"], np.stack([expected_state(0, max(k - 1, 0)) for k in range(8)])
    )
    # the next command after the capture is the one logged with the frame
    np.testing.assert_allclose(header["action"], np.stack([expected_action(0, k) for k in range(8)]))
    np.testing.assert_allclose(header["timestamp"], np.arange(8) / 10.0, atol=1e-9)
    log = McapSource(path, **kw, time_base="log").read(0, 8)
    np.testing.assert_allclose(log["state"], np.stack([expected_state(0, k) for k in range(8)]))


@pytest.mark.parametrize(
    ("fmt", "encoding"), [("jpeg", None), ("png", None), (None, "bgr8"), (None, "rgba8")]
)
def test_ros2_image_types(tmp_path, fmt, encoding):
    kw = {"image": "compressed", "compressed_format": fmt} if fmt else {"image": "raw", "encoding": encoding}
    path = make_ros2_mcap(tmp_path / "i.mcap", frames=4, size=(20, 28), **kw)
    d = McapSource(path).read(0, 4)
    assert d["image"].shape == (4, 20, 28, 3)
    _assert_frames(d, (20, 28), exact=fmt != "jpeg")


def test_ros2_bag_directory_and_directory_of_episodes(tmp_path):
    bag = make_ros2_bag(tmp_path / "episodes" / "run_a", frames=12, splits=3, episode=0)
    make_ros2_bag(tmp_path / "episodes" / "run_b", frames=7, splits=1, episode=1)
    make_ros2_mcap(tmp_path / "episodes" / "run_c.mcap", frames=5, episode=2)
    one = McapSource(bag, action_topic="/arm/command", state_topic="/joint_states")
    assert [e.length for e in one.scan().episodes] == [12]
    d = one.read(0, 12)
    _assert_frames(d, (32, 32), exact=True)
    np.testing.assert_allclose(d["action"][11], expected_action(0, 11))
    src = McapSource(tmp_path / "episodes", action_topic="/arm/command", state_topic="/joint_states")
    ix = src.scan()
    assert [(e.index, e.length) for e in ix.episodes] == [(0, 12), (1, 7), (2, 5)]
    with ThreadPoolExecutor(2) as pool:
        parts = list(pool.map(lambda a: src.read(a, min(a + 5, 24)), range(0, 24, 5)))
    full = src.read(0, 24)
    np.testing.assert_array_equal(np.concatenate([p["image"] for p in parts]), full["image"])
    assert full["episode_index"].tolist() == [0] * 12 + [1] * 7 + [2] * 5
    np.testing.assert_allclose(full["state"][12 + 3], expected_state(1, 3))
    clone = pickle.loads(pickle.dumps(src))
    np.testing.assert_array_equal(clone.read(10, 14)["image"], full["image"][10:14])
    assert clone.describe()["content"] == src.describe()["content"]


# ---- bad input -------------------------------------------------------------------------------


def test_truncated_file(tmp_path):
    path = make_protobuf_mcap(tmp_path / "t.mcap", frames=20, size=(64, 64))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(SourceError, match=r"t\.mcap: truncated or corrupt MCAP.*linear read stopped"):
        McapSource(path, action_topic="/action").scan()
    good = make_protobuf_mcap(tmp_path / "dir" / "a.mcap", frames=4)
    (tmp_path / "dir" / "b.mcap").write_bytes(data[: len(data) // 2])
    ix = McapSource(tmp_path / "dir", on_error="skip").scan()
    assert [e.length for e in ix.episodes] == [4] and "b.mcap" in ix.skipped[0]
    assert good.exists()


def test_no_image_topic_lists_topics(tmp_path):
    path = make_protobuf_mcap(tmp_path / "n.mcap", frames=3, image_topic="/x")
    # rewrite without images: keep only the signal topics
    from mcap.reader import make_reader
    from mcap.writer import Writer

    out = tmp_path / "noimg.mcap"
    with open(path, "rb") as src, open(out, "wb") as dst:
        w = Writer(dst)
        w.start()
        ids = {}
        for schema, channel, message in make_reader(src).iter_messages(topics=["/action", "/state"]):
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(ids[channel.topic], message.log_time, message.data, message.publish_time)
        w.finish()
    with pytest.raises(SourceError, match=r"noimg\.mcap: no image topic.*/action \(foxglove\.JointStates\)"):
        McapSource(out).scan()


def test_unknown_image_encoding(tmp_path):
    raw = make_protobuf_mcap(tmp_path / "yuv.mcap", frames=3, image="raw", raw_encoding="yuv422")
    with pytest.raises(
        SourceError, match=r"yuv\.mcap: topic '/camera/image' frame 0: unknown raw image encoding 'yuv422'"
    ):
        McapSource(raw).scan()
    comp = make_ros2_mcap(tmp_path / "h264.mcap", frames=3, image="compressed", compressed_format="h264")
    with pytest.raises(SourceError, match=r"frame 0: unknown compressed image format 'h264'"):
        McapSource(comp).scan()


def test_topic_that_does_not_exist_lists_topics(tmp_path):
    path = make_ros2_mcap(tmp_path / "r.mcap", frames=3)
    with pytest.raises(
        SourceError, match=r"action_topic '/joint_command' does not exist.*/arm/command.*/joint_states"
    ):
        McapSource(path, action_topic="/joint_command").scan()
    with pytest.raises(SourceError, match=r"'/status' has type 'std_msgs/msg/String', not an image type"):
        McapSource(path, image_topic="/status").scan()


def test_mixed_resolution_and_nan_action(tmp_path):
    mixed = make_protobuf_mcap(tmp_path / "mix.mcap", frames=5, sizes={3: (16, 16)})
    with pytest.raises(
        SourceError, match=r"mix\.mcap: topic '/camera/image' frame 3: image is 16x16 but earlier"
    ):
        McapSource(mixed).scan()
    nan = make_protobuf_mcap(tmp_path / "nan.mcap", frames=5, action_nan_at=2)
    with pytest.raises(SourceError, match=r"nan\.mcap: topic '/action' message 2 .*action is not finite"):
        McapSource(nan, action_topic="/action").scan()
    d = tmp_path / "eps"
    make_protobuf_mcap(d / "0.mcap", frames=4)
    make_protobuf_mcap(d / "1.mcap", frames=4, action_nan_at=1)
    ix = McapSource(d, action_topic="/action", on_error="skip").scan()
    assert [e.index for e in ix.episodes] == [0] and "1.mcap" in ix.skipped[0]


def test_missing_path(tmp_path):
    with pytest.raises(SourceError, match="no such MCAP file or directory"):
        McapSource(tmp_path / "nope.mcap").scan()
    with pytest.raises(SourceError, match=r"no \.mcap or \.bag files \(nor ROS 2 bag directories\)"):
        McapSource(tmp_path).scan()


def test_a_ground_truth_sidecar_beside_the_episodes_is_ingested(tmp_path):
    """The built-in generators' sidecar (rows = image frames of the files in name order) becomes
    gt_masks; when the scan drops frames the rows no longer line up, and the scan says so."""
    import zarr

    folder = tmp_path / "eps"
    folder.mkdir()
    make_json_mcap(folder / "a.mcap", frames=3)
    make_json_mcap(folder / "b.mcap", frames=2)

    def source() -> McapSource:
        return McapSource(folder, action_topic="/act", state_topic="/st")

    src = source()
    size = src.scan().image_shape[:2]
    masks = np.arange(5, dtype=np.uint8)[:, None, None] * np.ones((1, *size), np.uint8)
    g = zarr.open_group(str(folder / "soft_ground_truth.zarr"), mode="w")
    g.create_array("masks", data=masks)
    g.attrs["names"] = {"1": "cup"}
    src = source()
    index = src.scan()
    assert index.has_ground_truth and index.ground_truth_names == {1: "cup"}
    np.testing.assert_array_equal(src.read(2, 4)["gt_masks"][:, 0, 0], [2, 3])
    g.create_array("masks", data=masks[:4], overwrite=True)
    with pytest.raises(SourceError, match=r"soft_ground_truth.zarr: masks \(4, .*do not match the 5 frames"):
        source().scan()
