"""The mw_hammer demonstrations as ROS 1 bags (`rosbag record`'s format), written by rosbags' ROS 1 writer.

One bag per episode, ``<root>/episode_000000.bag`` ..., with three topics; frame t is at
T0 + t / 80 s (T0 = 2023-11-14 22:13:20 UTC, a wall-clock-like epoch), which is both its log
time and, for the image, its ``header.stamp``:

- ``/camera/image/compressed``: sensor_msgs/CompressedImage, format ``png`` (lossless), frame_id
  ``camera``;
- ``/state``: std_msgs/Float32MultiArray [hand_x, hand_y, hand_z, gripper_open];
- ``/action``: std_msgs/Float32MultiArray [dx, dy, dz, grip], the expert action taken at frame t.

The vectors carry no header, so they are paired by log time: at the image's own time, which the
default rules (`action_align = "next"`, `state_align = "nearest"`) pick.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.builtin import mw_hammer, mw_hammer_files, writer
from pipeline.builtin.mw_hammer_mcap import _png

NAME = "mw_hammer_bag"
DEFAULTS = dict(mw_hammer.DEFAULTS)
IMAGE_TOPIC, ACTION_TOPIC, STATE_TOPIC = "/camera/image/compressed", "/action", "/state"
T0_NS = 1_700_000_000 * 10**9


def write_episode(path: Path, item: writer.Item, fps: int = mw_hammer.FPS) -> None:
    """One episode as a ROS 1 bag (written to a temp name, then renamed)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    image_type, vector_type = "sensor_msgs/msg/CompressedImage", "std_msgs/msg/Float32MultiArray"
    with Writer(tmp) as w:
        img = w.add_connection(IMAGE_TOPIC, image_type, typestore=ts)
        act = w.add_connection(ACTION_TOPIC, vector_type, typestore=ts)
        st = w.add_connection(STATE_TOPIC, vector_type, typestore=ts)
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        for t in range(len(item.images)):
            ns = T0_NS + round(t * 1e9 / fps)
            for conn, vec in ((st, item.states[t]), (act, item.actions[t])):
                msg = T[vector_type](layout=layout, data=np.asarray(vec, np.float32))
                w.write(conn, ns, ts.serialize_ros1(msg, vector_type))
            stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            header = T["std_msgs/msg/Header"](seq=t, stamp=stamp, frame_id="camera")
            msg = T[image_type](
                header=header, format="png", data=np.frombuffer(_png(item.images[t]), np.uint8)
            )
            w.write(img, ns, ts.serialize_ros1(msg, image_type))
    tmp.replace(path)


def write_all(stage: Path, items, spec: writer.Spec, frames: int) -> dict:
    for ep, item in enumerate(items):
        write_episode(stage / f"episode_{ep:06d}.bag", item)
    return {"topics": {"image": IMAGE_TOPIC, "action": ACTION_TOPIC, "state": STATE_TOPIC}}


def generate(
    root: Path, *, seed: int = 0, episodes: int = 10, progress: bool = True, force: bool = False
) -> Path:
    """Simulate like mw_hammer (resumable cache), then write one ROS 1 bag per successful episode."""
    return mw_hammer_files.generate(
        NAME, root, write_all, seed=seed, episodes=episodes, progress=progress, force=force
    )
