"""ROS 1 bags (`.bag`) written by rosbags' own ROS 1 writer, read through the mcap kind with its
pairing rules: raw and compressed images, header stamps, a command topic without a header."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures_data import expected_action, expected_frame, expected_state

from pipeline.sources import make_source
from pipeline.sources.base import SourceError
from pipeline.sources.inspect import format_report, inspect_path

SIZE = (12, 16)
T0 = 1_650_000_000 * 10**9
PERIOD = 100_000_000  # 10 Hz camera
LOG_DELAY = 15_000_000  # an image is logged 15 ms after its stamp
CMD_AFTER = 3_000_000  # the command for frame k is logged 3 ms after the frame
STATE_STAMP_AFTER = 4_000_000  # joint state k is stamped 4 ms after frame k's stamp


def write_ros1_bag(
    path: Path,
    episode: int = 0,
    frames: int = 6,
    image: str = "raw",
    with_image: bool = True,
    compression: str | None = None,
) -> Path:
    """/camera/image_raw (sensor_msgs/Image rgb8) or /camera/image/compressed (PNG), /cmd
    (std_msgs/Float64MultiArray, no header) and /joint_states (sensor_msgs/JointState)."""
    import io

    from PIL import Image
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types

    def header(t: int, seq: int):
        return T["std_msgs/msg/Header"](
            seq=seq, stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id="cam"
        )

    events = []
    for k in range(frames):
        stamp = T0 + k * PERIOD
        img = expected_frame(episode, k, SIZE)
        if with_image and image == "raw":
            typ = "sensor_msgs/msg/Image"
            h, w = SIZE
            msg = T[typ](
                header=header(stamp, k),
                height=h,
                width=w,
                encoding="rgb8",
                is_bigendian=0,
                step=w * 3,
                data=img.reshape(-1),
            )
            events.append((stamp + LOG_DELAY, "/camera/image_raw", typ, msg))
        elif with_image:
            typ = "sensor_msgs/msg/CompressedImage"
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="PNG")
            msg = T[typ](header=header(stamp, k), format="png", data=np.frombuffer(buf.getvalue(), np.uint8))
            events.append((stamp + LOG_DELAY, "/camera/image/compressed", typ, msg))
        typ = "std_msgs/msg/Float64MultiArray"
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        msg = T[typ](layout=layout, data=expected_action(episode, k).astype(np.float64))
        events.append((stamp + LOG_DELAY + CMD_AFTER, "/cmd", typ, msg))
        typ = "sensor_msgs/msg/JointState"
        msg = T[typ](
            header=header(stamp + STATE_STAMP_AFTER, k),
            name=["a", "b", "c"],
            position=expected_state(episode, k).astype(np.float64),
            velocity=np.zeros(0),
            effort=np.zeros(0),
        )
        events.append((stamp + STATE_STAMP_AFTER + 1_000_000, "/joint_states", typ, msg))
    path.parent.mkdir(parents=True, exist_ok=True)
    w = Writer(path)
    if compression:
        w.set_compression(Writer.CompressionFormat[compression])
    with w:
        conns = {}
        for t, topic, typ, msg in sorted(events, key=lambda e: e[0]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, ts.serialize_ros1(msg, typ))
    return path


def source(path: Path, **opts):
    return make_source(
        "mcap", {"path": str(path), "action_topic": "/cmd", "state_topic": "/joint_states", **opts}
    )


@pytest.mark.parametrize(
    ("image", "compression"), [("raw", None), ("compressed", None), ("raw", "BZ2"), ("raw", "LZ4")]
)
def test_frames_actions_and_states_pair_by_header_stamps(tmp_path, image, compression):
    path = write_ros1_bag(tmp_path / "ep.bag", episode=1, image=image, compression=compression)
    src = source(path)
    index = src.scan()
    assert index.n_frames == 6 and index.dropped_frames == 0
    assert index.fps == pytest.approx(10.0)
    out = src.read(0, 6)
    np.testing.assert_array_equal(out["image"], [expected_frame(1, k, SIZE) for k in range(6)])
    np.testing.assert_array_equal(out["action"], [expected_action(1, k) for k in range(6)])
    np.testing.assert_array_equal(out["state"], [expected_state(1, k) for k in range(6)])
    np.testing.assert_allclose(out["timestamp"], np.arange(6) * 0.1)


def test_a_directory_of_bags_is_one_episode_each(tmp_path):
    write_ros1_bag(tmp_path / "b.bag", episode=1, frames=4)
    write_ros1_bag(tmp_path / "a.bag", episode=0, frames=3)
    src = source(tmp_path)
    index = src.scan()
    assert [e.length for e in index.episodes] == [3, 4]
    out = src.read(2, 5)
    np.testing.assert_array_equal(
        out["image"], [expected_frame(0, 2, SIZE), expected_frame(1, 0, SIZE), expected_frame(1, 1, SIZE)]
    )


def test_a_bag_without_an_image_topic_lists_its_topics(tmp_path):
    path = write_ros1_bag(tmp_path / "ep.bag", with_image=False)
    with pytest.raises(SourceError, match=r"ep\.bag: no image topic .*topics present: /cmd .*/joint_states"):
        source(path).scan()


def test_a_truncated_bag_is_named(tmp_path):
    path = write_ros1_bag(tmp_path / "ep.bag")
    raw = path.read_bytes()
    path.write_bytes(raw[:200])
    with pytest.raises(SourceError, match=r"ep\.bag: unreadable ROS 1 bag"):
        source(path).scan()


def test_inspect_reports_topics_and_pairing(tmp_path):
    path = write_ros1_bag(tmp_path / "ep.bag")
    report = inspect_path(path)
    topics = {t["topic"]: t for t in report["episodes"][0]["files"][0]["topics"]}
    assert topics["/camera/image_raw"]["image"] and topics["/camera/image_raw"]["count"] == 6
    assert topics["/cmd"]["schema"] == "std_msgs/msg/Float64MultiArray"
    assert topics["/joint_states"]["rate_hz"] == pytest.approx(10.0)
    pairing = {o["topic"]: o for o in report["episodes"][0]["pairing"]["topics"]}
    assert pairing["/cmd"]["next_median_ms"] == pytest.approx(CMD_AFTER / 1e6)
    assert "[ROS 1]" in format_report(report)
