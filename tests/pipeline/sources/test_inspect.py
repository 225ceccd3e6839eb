"""`soft inspect` on real MCAP files, ROS 2 bags and LeRobot roots written by their own writers."""

from __future__ import annotations

import json

import pytest
from fixtures_data import make_lerobot_dataset, make_protobuf_mcap, make_ros2_bag, make_ros2_mcap

from pipeline.cli import main
from pipeline.sources.inspect import inspect_path


def _topics(report, file_no=0, ep=0):
    return {t["topic"]: t for t in report["episodes"][ep]["files"][file_no]["topics"]}


def test_ros2_rates_and_counts_from_the_index(tmp_path):
    path = make_ros2_mcap(
        tmp_path / "r.mcap", frames=20, camera_hz=10, joint_hz=50, command_hz=20, chunk_size=4096
    )
    rep = inspect_path(path)
    f = rep["episodes"][0]["files"][0]
    assert f["indexed"] and f["error"] is None and f["duration_s"] == pytest.approx(1.98, abs=0.03)
    t = _topics(rep)
    assert t["/camera/image_raw"]["count"] == 20 and t["/camera/image_raw"]["image"]
    assert (
        t["/camera/image_raw"]["schema"] == "sensor_msgs/msg/Image"
        and t["/camera/image_raw"]["encoding"] == "cdr"
    )
    assert t["/joint_states"]["count"] == 100 and t["/joint_states"]["rate_hz"] == pytest.approx(50, rel=1e-3)
    assert t["/arm/command"]["rate_hz"] == pytest.approx(20, rel=1e-3)
    assert t["/camera/image_raw"]["rate_hz"] == pytest.approx(10, rel=1e-3)
    assert t["/status"]["count"] == 2 and not t["/status"]["image"]


def test_unindexed_and_truncated_files(tmp_path):
    lin = inspect_path(make_protobuf_mcap(tmp_path / "lin.mcap", frames=9, indexed=False))
    f = lin["episodes"][0]["files"][0]
    assert not f["indexed"] and f["error"] is None
    t = _topics(lin)
    assert t["/camera/image"]["count"] == 9 and t["/camera/image"]["schema"] == "foxglove.CompressedImage"
    assert t["/log"]["count"] == 3 and t["/camera/image"]["rate_hz"] == pytest.approx(10)
    p = make_protobuf_mcap(tmp_path / "t.mcap", frames=9, indexed=False)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    f = inspect_path(p)["episodes"][0]["files"][0]
    assert "truncated" in f["error"]
    assert 0 < {t["topic"]: t for t in f["topics"]}["/camera/image"]["count"] < 9


def test_cli_on_a_bag_directory_and_a_lerobot_root(tmp_path, capsys):
    bag = make_ros2_bag(tmp_path / "bag", frames=10, splits=2)
    assert main(["inspect", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "bag_0.mcap" in out and "bag_1.mcap" in out and "/joint_states" in out and "[image]" in out
    assert main(["inspect", "--json", str(bag)]) == 0
    rep = json.loads(capsys.readouterr().out)
    counts = [_topics(rep, i)["/camera/image_raw"]["count"] for i in range(2)]
    assert counts == [5, 5]
    root = make_lerobot_dataset(tmp_path / "lr", episodes=2, frames=3, size=(16, 16))
    assert main(["inspect", str(root)]) == 0
    out = capsys.readouterr().out
    assert "2 episodes, 6 frames at 10 fps" in out and "observation.images.front" in out
    assert main(["inspect", str(tmp_path / "missing")]) == 2
    assert "no such MCAP file" in capsys.readouterr().err


def test_sqlite3_bag_and_the_measured_pairing_offsets(tmp_path, capsys):
    from fixtures_data import BAG_COMMAND_AFTER_NS, make_rosbags_bag

    bag = make_rosbags_bag(tmp_path / "bag", frames=10, storage="sqlite3", compression="message")
    rep = inspect_path(bag)
    t = _topics(rep)
    assert t["/camera/image_raw"]["count"] == 10 and t["/camera/image_raw"]["image"]
    assert t["/joint_states"]["rate_hz"] == pytest.approx(50, rel=0.02)
    pairing = {o["topic"]: o for o in rep["episodes"][0]["pairing"]["topics"]}
    cmd = pairing["/cmd"]
    # every command is logged 3 ms after its frame: next = 3 ms; the previous one is the frame before's
    assert cmd["next_median_ms"] == pytest.approx(BAG_COMMAND_AFTER_NS / 1e6)
    assert cmd["next_max_ms"] == pytest.approx(BAG_COMMAND_AFTER_NS / 1e6)
    assert cmd["previous_median_ms"] == pytest.approx(100 - BAG_COMMAND_AFTER_NS / 1e6)
    assert cmd["frames_without_previous"] == 1 and cmd["frames_without_next"] == 0
    assert main(["inspect", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "[sqlite3, zstd per message]" in out and "pairing with /camera/image_raw" in out
    assert "/cmd" in out and "next      3.0 /      3.0" in out
