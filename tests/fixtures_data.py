"""Reusable builders of small, real demonstration datasets for tests and benchmarks.

Everything here writes files with the formats' own writers (lerobot's
``LeRobotDataset.create``, mcap's writers), so tests exercise the same bytes a
user's recorder produces. Frames are deterministic functions of (episode,
frame) so a reader's output can be checked against `expected_frame`.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def expected_frame(episode: int, frame: int, size: tuple[int, int]) -> np.ndarray:
    """Smooth, compressible image (H,W,3) u8 that differs per episode and frame.

    Smooth gradients survive lossy video coding within a few grey levels, so a
    test can compare decoded frames to this with a tolerance and still tell
    frame k from frame k+1.
    """
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = (xx / max(w - 1, 1)) * 200 + 20
    g = (yy / max(h - 1, 1)) * 200 + 20
    b = np.full_like(r, 30 + (frame * 23 + episode * 71) % 190)
    img = np.stack([r, g, b], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


def expected_action(episode: int, frame: int, dim: int = 4) -> np.ndarray:
    return (np.arange(dim, dtype=np.float32) + episode * 10 + frame * 0.5).astype(np.float32)


def expected_state(episode: int, frame: int, dim: int = 3) -> np.ndarray:
    return (-np.arange(dim, dtype=np.float32) - episode * 10 - frame * 0.25).astype(np.float32)


def make_lerobot_dataset(
    root: str | Path,
    episodes: int = 2,
    frames: int | list[int] = 8,
    size: tuple[int, int] = (32, 32),
    *,
    fps: int = 10,
    use_videos: bool = True,
    camera_key: str = "observation.images.front",
    extra_camera_key: str | None = None,
    action_dim: int = 4,
    state_dim: int = 3,
    repo_id: str = "test/soft_fixture",
    task: str = "pick up the cup",
    actions_override: dict[tuple[int, int], np.ndarray] | None = None,
    sizes: list[tuple[int, int]] | None = None,
    vcodec: str = "h264",
) -> Path:
    """Write a LeRobot v3.0 dataset at ``root`` with lerobot's own writer; return root.

    ``frames`` is one length for every episode or a list of lengths. Images
    follow `expected_frame`, actions `expected_action`, states `expected_state`.
    ``actions_override[(ep, frame)]`` replaces one action (e.g. with NaN) to
    write bad data through the real writer. ``sizes`` gives each episode its
    own image size (mixed resolution; needs use_videos=False, the feature shape
    is the first size). Video uses h264 (GOP of 4) by default because every
    PyAV wheel decodes it quickly; `vcodec="libsvtav1"` gives lerobot's default AV1.
    """
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    lengths = [frames] * episodes if isinstance(frames, int) else list(frames)
    h, w = size
    vis = "video" if use_videos else "image"
    features: dict[str, dict] = {
        camera_key: {"dtype": vis, "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
    }
    if extra_camera_key:
        features[extra_camera_key] = dict(features[camera_key])
    if vcodec == "h264":
        enc = RGBEncoderConfig(vcodec="h264", g=4, crf=18, preset="ultrafast")
    else:  # e.g. lerobot's default "libsvtav1" (what most hub datasets use)
        enc = RGBEncoderConfig(vcodec=vcodec)
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=fps, features=features, root=root, use_videos=use_videos, rgb_encoder=enc
    )
    overrides = actions_override or {}
    for ep, n in enumerate(lengths):
        eh, ew = sizes[ep] if sizes else size
        for k in range(n):
            img = expected_frame(ep, k, (eh, ew))
            frame = {
                camera_key: img,
                "action": overrides.get((ep, k), expected_action(ep, k, action_dim)),
                "observation.state": expected_state(ep, k, state_dim),
                "task": task,
            }
            if extra_camera_key:
                frame[extra_camera_key] = 255 - img
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


# ---- MCAP ------------------------------------------------------------------------------------

T0_NS = 1_700_000_000_000_000_000  # a realistic unix epoch start for log times


def _raw_pixels(img: np.ndarray, encoding: str) -> np.ndarray:
    """`img` (RGB) laid out as a raw image of `encoding` (unknown encodings: the RGB bytes)."""
    alpha = np.full((*img.shape[:2], 1), 255, np.uint8)
    layouts = {
        "rgb8": img,
        "bgr8": img[..., ::-1],
        "mono8": img[..., :1],
        "rgba8": np.concatenate([img, alpha], 2),
        "bgra8": np.concatenate([img[..., ::-1], alpha], 2),
    }
    return layouts.get(encoding, img)


def _jpeg(img: np.ndarray, fmt: str = "jpeg") -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG" if fmt == "jpeg" else fmt.upper(), quality=95)
    return buf.getvalue()


def make_protobuf_mcap(
    path: str | Path,
    frames: int = 8,
    size: tuple[int, int] = (32, 32),
    *,
    fps: float = 10.0,
    episode: int = 0,
    image: str = "compressed",
    fmt: str = "jpeg",
    raw_encoding: str = "rgb8",
    image_topic: str = "/camera/image",
    action_topic: str | None = "/action",
    state_topic: str | None = "/state",
    signal_lag_s: float = 0.01,
    action_nan_at: int | None = None,
    sizes: dict[int, tuple[int, int]] | None = None,
    indexed: bool = True,
    extra_topics: bool = True,
) -> Path:
    """An MCAP of foxglove protobuf messages: CompressedImage (or RawImage) frames at `fps`, the action
    as foxglove.JointStates logged `signal_lag_s` after each frame (the command issued in response to
    it), the state logged `signal_lag_s` before it, plus an unrelated Log topic.

    `indexed=False` writes an unchunked file without chunk indexes (readers must scan linearly);
    `sizes[k]` gives frame k another resolution; `action_nan_at=k` writes a NaN into action k.
    """
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.JointState_pb2 import JointState
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def joints(values: np.ndarray) -> JointStates:
        return JointStates(joints=[JointState(name=f"j{i}", position=float(v)) for i, v in enumerate(values)])

    def image_msg(k: int):
        hw = (sizes or {}).get(k, size)
        img = expected_frame(episode, k, hw)
        if image == "compressed":
            return CompressedImage(
                frame_id="cam", format=fmt, data=_jpeg(img, "png" if fmt == "png" else "jpeg")
            )
        enc = raw_encoding
        data = _raw_pixels(img, enc)
        data = np.ascontiguousarray(data)
        return RawImage(
            frame_id="cam",
            width=hw[1],
            height=hw[0],
            encoding=enc,
            step=data.shape[1] * data.shape[2],
            data=data.tobytes(),
        )

    events: list[tuple[int, str, object]] = []
    for k in range(frames):
        t = T0_NS + round(k / fps * 1e9)
        lag = int(signal_lag_s * 1e9)
        events.append((t, image_topic, image_msg(k)))
        if action_topic:
            a = expected_action(episode, k).astype(np.float64)
            if action_nan_at == k:
                a[1] = np.nan
            events.append((t + lag, action_topic, joints(a)))
        if state_topic:
            events.append((t - lag, state_topic, joints(expected_state(episode, k).astype(np.float64))))
        if extra_topics and k % 3 == 0:
            events.append((t, "/log", Log(message=f"frame {k}", level=1)))
    events.sort(key=lambda e: e[0])
    if indexed:
        from mcap_protobuf.writer import Writer

        with open(path, "wb") as fh:
            w = Writer(fh)
            for t, topic, msg in events:
                w.write_message(topic, msg, log_time=t, publish_time=t)
            w.finish()
    else:
        from mcap.writer import IndexType
        from mcap.writer import Writer as McapWriter
        from mcap_protobuf.schema import register_schema

        with open(path, "wb") as fh:
            w = McapWriter(fh, use_chunking=False, index_types=IndexType.NONE, use_summary_offsets=False)
            w.start(profile="", library="soft-tests")
            channels: dict[str, int] = {}
            for t, topic, msg in events:
                if topic not in channels:
                    sid = register_schema(w, type(msg))
                    channels[topic] = w.register_channel(
                        topic=topic, message_encoding="protobuf", schema_id=sid
                    )
                w.add_message(channels[topic], log_time=t, data=msg.SerializeToString(), publish_time=t)
            w.finish()
    return path


def make_json_mcap(
    path: str | Path, frames: int = 6, size: tuple[int, int] = (24, 24), fps: float = 10.0
) -> Path:
    """Protobuf CompressedImage frames with JSON-encoded action ({"action": [...]}, logged 1 µs after its
    frame) and state (a list, 1 µs before) topics."""
    import json

    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import Writer as McapWriter
    from mcap_protobuf.schema import register_schema

    path = Path(path)
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start(profile="", library="soft-tests")
        img_ch = w.register_channel("/cam", "protobuf", register_schema(w, CompressedImage))
        js = w.register_schema("soft.Vector", "jsonschema", b'{"type": "object"}')
        act_ch = w.register_channel("/act", "json", js)
        st_ch = w.register_channel(
            "/st", "json", w.register_schema("soft.List", "jsonschema", b'{"type": "array"}')
        )
        for k in range(frames):
            t = T0_NS + round(k / fps * 1e9)
            w.add_message(
                act_ch, t + 1000, json.dumps({"action": expected_action(0, k).tolist()}).encode(), t
            )
            w.add_message(st_ch, t - 1000, json.dumps(expected_state(0, k).tolist()).encode(), t)
            msg = CompressedImage(format="jpeg", data=_jpeg(expected_frame(0, k, size)))
            w.add_message(img_ch, t, msg.SerializeToString(), t)
        w.finish()
    return path


_SEP = "\n" + "=" * 80 + "\n"
_HEADER = (
    "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
    + _SEP
    + ("MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec")
)
ROS2_MSGDEFS = {
    "sensor_msgs/msg/Image": "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data" + _SEP + _HEADER,
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data" + _SEP + _HEADER,
    "sensor_msgs/msg/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\n"
    "float64[] velocity\nfloat64[] effort" + _SEP + _HEADER,
    "std_msgs/msg/Float64MultiArray": "std_msgs/MultiArrayLayout layout\nfloat64[] data"
    + _SEP
    + "MSG: std_msgs/MultiArrayLayout\nMultiArrayDimension[] dim\nuint32 data_offset"
    + _SEP
    + "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride",
    "geometry_msgs/msg/Twist": "Vector3 linear\nVector3 angular"
    + _SEP
    + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
    "std_msgs/msg/String": "string data",
}


def _stamp(t: int) -> dict:
    return {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}, "frame_id": "base"}


def ros2_image(img: np.ndarray, t: int, encoding: str = "rgb8", stamp: int | None = None) -> dict:
    data = _raw_pixels(img, encoding)
    data = np.ascontiguousarray(data)
    h, w = img.shape[:2]
    return {
        "header": _stamp(t if stamp is None else stamp),
        "height": h,
        "width": w,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": w * data.shape[2],
        "data": data.tobytes(),
    }


def make_ros2_mcap(
    path: str | Path,
    frames: int = 8,
    size: tuple[int, int] = (32, 32),
    *,
    episode: int = 0,
    camera_hz: float = 10.0,
    joint_hz: float = 50.0,
    command_hz: float = 20.0,
    image: str = "raw",
    encoding: str = "rgb8",
    compressed_format: str = "jpeg",
    t_start: int = T0_NS,
    chunk_size: int = 1024 * 1024,
    window: tuple[int, int] | None = None,
    capture_lag_ns: int = 0,
) -> Path:
    """A ROS 2 MCAP (cdr) written with mcap-ros2-support's Writer: topics at different rates.

    /camera/image_raw (sensor_msgs/msg/Image, or /camera/image/compressed CompressedImage) at camera_hz;
    /joint_states (JointState, position = expected_state of the latest camera frame) at joint_hz;
    /arm/command (Float64MultiArray, data = expected_action) at command_hz; /cmd_vel (Twist) at 5 Hz;
    /rosout-like /status (String) at 1 Hz. Signals sampled at a time t take the values of the frame
    k = floor(t * camera_hz), so a frame's latest signal carries that frame's values.
    `window=(k0, k1)` keeps only the messages logged while frames k0..k1-1 were current (a bag split).
    `capture_lag_ns`: images are stamped (header.stamp) that long before they are logged, as a camera
    driver stamps the capture; every other header stamp equals its log time.
    """
    from mcap_ros2.writer import Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    duration = frames / camera_hz
    events: list[tuple[int, str, str, dict]] = []

    def times(hz: float):
        n = int(np.floor(duration * hz - 1e-9)) + 1
        return [t_start + round(i / hz * 1e9) for i in range(n)]

    def frame_at(t: int) -> int:
        return min(int(np.floor((t - t_start) / 1e9 * camera_hz + 1e-6)), frames - 1)

    for k, t in enumerate(times(camera_hz)[:frames]):
        img = expected_frame(episode, k, size)
        if image == "raw":
            msg = ros2_image(img, t, encoding, stamp=t - capture_lag_ns)
            events.append((t, "/camera/image_raw", "sensor_msgs/msg/Image", msg))
        else:
            data = _jpeg(img, "png" if compressed_format == "png" else "jpeg")
            msg = {"header": _stamp(t - capture_lag_ns), "format": compressed_format, "data": data}
            events.append((t, "/camera/image/compressed", "sensor_msgs/msg/CompressedImage", msg))
    for t in times(joint_hz):
        st = expected_state(episode, frame_at(t)).astype(float).tolist()
        msg = {
            "header": _stamp(t),
            "name": [f"j{i}" for i in range(len(st))],
            "position": st,
            "velocity": [0.0] * len(st),
            "effort": [],
        }
        events.append((t, "/joint_states", "sensor_msgs/msg/JointState", msg))
    for t in times(command_hz):
        a = expected_action(episode, frame_at(t)).astype(float).tolist()
        msg = {"layout": {"dim": [], "data_offset": 0}, "data": a}
        events.append((t, "/arm/command", "std_msgs/msg/Float64MultiArray", msg))
    for t in times(5.0):
        v = float(frame_at(t))
        events.append(
            (
                t,
                "/cmd_vel",
                "geometry_msgs/msg/Twist",
                {"linear": {"x": v, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": -v}},
            )
        )
    for t in times(1.0):
        events.append((t, "/status", "std_msgs/msg/String", {"data": "ok"}))
    events.sort(key=lambda e: e[0])
    if window is not None:
        lo, hi = (t_start + round(k / camera_hz * 1e9) for k in window)
        events = [e for e in events if lo <= e[0] < hi]
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size)
        schemas = {}
        for t, topic, dtype, msg in events:
            if dtype not in schemas:
                schemas[dtype] = w.register_msgdef(dtype, ROS2_MSGDEFS[dtype])
            w.write_message(topic, schemas[dtype], msg, log_time=t, publish_time=t)
        w.finish()
    return path


def make_ros2_bag(
    bag_dir: str | Path,
    frames: int = 12,
    size: tuple[int, int] = (32, 32),
    *,
    splits: int = 2,
    episode: int = 0,
    **kw,
) -> Path:
    """A ROS 2 bag directory (metadata.yaml + `<name>_<i>.mcap` split files), as `ros2 bag record -s mcap` writes."""
    import yaml

    bag_dir = Path(bag_dir)
    bag_dir.mkdir(parents=True, exist_ok=True)
    camera_hz = kw.get("camera_hz", 10.0)
    per = int(np.ceil(frames / splits))
    rel = []
    for i in range(splits):
        k0, k1 = i * per, min((i + 1) * per, frames)
        if k0 >= k1:
            break
        name = f"{bag_dir.name}_{i}.mcap"
        make_ros2_mcap(bag_dir / name, frames=frames, size=size, episode=episode, window=(k0, k1), **kw)
        rel.append(name)
    meta = {
        "rosbag2_bagfile_information": {
            "version": 8,
            "storage_identifier": "mcap",
            "relative_file_paths": rel,
            "duration": {"nanoseconds": int(frames / camera_hz * 1e9)},
            "starting_time": {"nanoseconds_since_epoch": T0_NS},
            "message_count": 0,
            "topics_with_message_count": [],
            "compression_format": "",
            "compression_mode": "",
        }
    }
    (bag_dir / "metadata.yaml").write_text(yaml.safe_dump(meta))
    return bag_dir


def make_lerobot_v21_dataset(
    root: str | Path, episodes: int = 2, frames: int | list[int] = 6, size: tuple[int, int] = (32, 32), **kw
) -> Path:
    """A LeRobot v2.1 dataset (per-episode parquet and mp4 files, meta/*.jsonl) at `root`.

    lerobot 0.6 writes only v3.0, so this writes a v3.0 dataset with lerobot next to `root` and lays it
    out as v2.1 the way lerobot 0.2/0.3 did: data/chunk-000/episode_000000.parquet, videos/chunk-000/
    <camera>/episode_000000.mp4 (each video starting at t=0, re-encoded with PyAV), meta/info.json
    with codebase_version "v2.1", meta/episodes.jsonl and meta/tasks.jsonl.
    """
    import json
    import shutil

    import av
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    root = Path(root)
    v3 = make_lerobot_dataset(
        root.with_name(root.name + "_v3src"), episodes=episodes, frames=frames, size=size, **kw
    )
    info = json.loads((v3 / "meta" / "info.json").read_text())
    cams = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    table = pq.read_table(v3 / "data/chunk-000/file-000.parquet")
    (root / "meta").mkdir(parents=True, exist_ok=True)
    lengths = []
    for ep in range(episodes):
        rows = table.filter(pc.equal(table["episode_index"], ep))
        lengths.append(rows.num_rows)
        out = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, out)
    for cam in cams:
        src = v3 / f"videos/{cam}/chunk-000/file-000.mp4"
        with av.open(str(src)) as c:
            decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        start = 0
        for ep, n in enumerate(lengths):
            out = root / f"videos/chunk-000/{cam}/episode_{ep:06d}.mp4"
            out.parent.mkdir(parents=True, exist_ok=True)
            with av.open(str(out), "w") as c:
                st = c.add_stream("libx264", rate=info["fps"])
                st.width, st.height, st.pix_fmt = size[1], size[0], "yuv420p"
                st.options = {"crf": "12", "g": "3"}
                for img in decoded[start : start + n]:
                    for pkt in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                        c.mux(pkt)
                for pkt in st.encode():
                    c.mux(pkt)
            start += n
    info.update(
        codebase_version="v2.1",
        data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        total_chunks=1,
        total_videos=len(cams) * episodes,
    )
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    task = kw.get("task", "pick up the cup")
    (root / "meta" / "episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": ep, "tasks": [task], "length": n}) + "\n"
            for ep, n in enumerate(lengths)
        )
    )
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": task}) + "\n")
    shutil.rmtree(v3)
    return root


# Runner settings that keep a store small and quick: 56 px frames (a 4x4 DINOv2 patch grid),
# 4-frame chunks, background removal off (these gradient images have no background to vote on).
FAST_STORE = ("run.chunk_frames=4", "ingest.size=56", "background.enabled=false")


def build_store(dataset: str, store: str | Path, sets=(), **run_kw):
    """Run the real pipeline on a registered dataset (SOFT_DATASETS must name its registry dir);
    returns the RunReport."""
    from pipeline.engine.config import build_config
    from pipeline.engine.dataset_source import open_source
    from pipeline.engine.registry import all_stages
    from pipeline.engine.runner import run
    from pipeline.store import store_location

    config = build_config(dataset, list(all_stages()), [*FAST_STORE, *sets])
    source = open_source(config.dataset, on_error=run_kw.pop("on_error", "raise"), progress=False)
    return run(
        config,
        store_location(store),
        source,
        progress=False,
        echo=run_kw.pop("echo", lambda s: None),
        **run_kw,
    )


def build_tiny(tmp_path_factory, tiny_lerobot: Path, name: str):
    """`tiny_lerobot` through every stage with FAST_STORE settings into a new store `name` (its
    suffix picks the engine); (path, RunReport)."""
    import pytest

    reg = tmp_path_factory.mktemp("tiny_registry")
    (reg / "tiny.toml").write_text(
        f'kind = "lerobot"\nroot = "{tiny_lerobot}"\nrepo_id = "test/soft_fixture"\n'
    )
    path = tmp_path_factory.mktemp("stores") / name
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(reg))
        report = build_store("tiny", path)
    return path, report


def register_builtin(registry: str | Path, name: str, generator: str, root: str | Path, **options) -> Path:
    """Write a registry entry `name` for built-in `generator` generating into `root` (options such as
    episodes/images/seed go to its [options]); returns the registry dir, for SOFT_DATASETS."""
    registry = Path(registry)
    registry.mkdir(parents=True, exist_ok=True)
    lines = [
        'kind = "builtin"',
        f'generator = "{generator}"',
        f'root = "{root}"',
        f'repo_id = "soft/{name}"',
        'camera_key = "observation.image"',
        'action_key = "action"',
        'state_key = "observation.state"',
        "[options]",
        *(f"{k} = {v}" for k, v in options.items()),
    ]
    (registry / f"{name}.toml").write_text("\n".join(lines) + "\n")
    return registry


# ---- ROS 2 bags written by rosbags (an independent writer), with real clock offsets ------------------

BAG_FRAME_PERIOD_NS = 100_000_000  # camera at 10 Hz
BAG_CAPTURE_TO_LOG_NS = 15_000_000  # an image is logged 15 ms after its header stamp (capture)
BAG_COMMAND_AFTER_NS = 3_000_000  # the command for a frame is published 3 ms after the frame is logged
BAG_JOINT_PERIOD_NS = 20_000_000  # joint states at 50 Hz ...
BAG_JOINT_LOG_DELAY_NS = 1_000_000  # ... logged 1 ms after their stamp


def bag_joint_jitter(j: int) -> int:
    """Stamp jitter (0-2 ms) of joint sample j, deterministic."""
    return (j * 7919) % 2_000_001


def bag_joint_position(t_ns: int) -> np.ndarray:
    """Joint positions as a linear function of time since T0, so interpolation is exact."""
    s = (t_ns - T0_NS) / 1e9
    return np.array([s, 2 * s, -s], np.float64)


def make_rosbags_bag(
    bag_dir: str | Path,
    frames: int = 10,
    size: tuple[int, int] = (24, 32),
    *,
    storage: str = "sqlite3",
    compression: str | None = None,
    image: str = "raw",
    episode: int = 0,
    with_command: bool = True,
) -> Path:
    """A ROS 2 bag written by the `rosbags` package, timed like a teleop log.

    - /camera/image_raw (sensor_msgs/msg/Image rgb8) or /camera/image/compressed (PNG): frame k has
      header.stamp = T0 + k * 100 ms and is logged 15 ms later.
    - /cmd (std_msgs/msg/Float64MultiArray, no header): expected_action(episode, k), published 3 ms
      after frame k is logged.
    - /joint_states (sensor_msgs/msg/JointState) at 50 Hz: sample j stamped T0 + j * 20 ms + 0-2 ms
      jitter and logged 1 ms after; position = bag_joint_position(stamp).

    storage "sqlite3" (.db3) or "mcap"; compression None, "file" or "message" (zstd).
    """
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    bag_dir = Path(bag_dir)
    bag_dir.parent.mkdir(parents=True, exist_ok=True)

    def header(t: int):
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=t // 1_000_000_000, nanosec=t % 1_000_000_000),
            frame_id="cam",
        )

    events: list[tuple[int, str, object, str]] = []
    img_topic = "/camera/image_raw" if image == "raw" else "/camera/image/compressed"
    for k in range(frames):
        stamp = T0_NS + k * BAG_FRAME_PERIOD_NS
        logged = stamp + BAG_CAPTURE_TO_LOG_NS
        img = expected_frame(episode, k, size)
        if image == "raw":
            h, w = size
            typ = "sensor_msgs/msg/Image"
            msg = T[typ](
                header=header(stamp),
                height=h,
                width=w,
                encoding="rgb8",
                is_bigendian=0,
                step=w * 3,
                data=np.ascontiguousarray(img).reshape(-1),
            )
        else:
            typ = "sensor_msgs/msg/CompressedImage"
            msg = T[typ](header=header(stamp), format="png", data=np.frombuffer(_jpeg(img, "png"), np.uint8))
        events.append((logged, img_topic, msg, typ))
        if with_command:
            typ = "std_msgs/msg/Float64MultiArray"
            layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
            cmd = T[typ](layout=layout, data=expected_action(episode, k).astype(np.float64))
            events.append((logged + BAG_COMMAND_AFTER_NS, "/cmd", cmd, typ))
    n_joint = (frames * BAG_FRAME_PERIOD_NS) // BAG_JOINT_PERIOD_NS + 2
    for j in range(n_joint):
        stamp = T0_NS + j * BAG_JOINT_PERIOD_NS + bag_joint_jitter(j)
        typ = "sensor_msgs/msg/JointState"
        msg = T[typ](
            header=header(stamp),
            name=["j0", "j1", "j2"],
            position=bag_joint_position(stamp),
            velocity=np.zeros(3),
            effort=np.zeros(0),
        )
        events.append((stamp + BAG_JOINT_LOG_DELAY_NS, "/joint_states", msg, typ))
    events.sort(key=lambda e: e[0])
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    writer = Writer(bag_dir, version=9, storage_plugin=plugin)
    if compression:
        mode = {"file": CompressionMode.FILE, "message": CompressionMode.MESSAGE}[compression]
        writer.set_compression(mode, CompressionFormat.ZSTD)
    with writer as w:
        conns = {}
        for t, topic, msg, typ in events:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, ts.serialize_cdr(msg, typ))
    return bag_dir


# ---- RLBench's own layout (tools/dataset_generator.py), with pickles of RLBench's classes ---------------

RLB_BACKGROUND_HANDLE = 10 + 256 * 3  # the table: most of every frame
RLB_CUP_HANDLE = 97
RLB_DISTRACTOR_HANDLE = 70000  # uses the blue byte too


def rlb_joints(episode: int, k: int) -> np.ndarray:
    return np.array([episode + 0.1 * k + 0.01 * j for j in range(7)], np.float64)


def rlb_gripper_open(k: int) -> float:
    return 1.0 if k < 3 else 0.0


def rlb_pose(episode: int, k: int) -> np.ndarray:
    return np.array([0.3 + 0.01 * k, -0.1 * episode, 0.8, 0.0, 0.0, 0.0, 1.0], np.float64)


def rlb_handles(episode: int, k: int, size: tuple[int, int]) -> np.ndarray:
    """Handle map of frame k: the table everywhere, a cup square moving right, a fixed distractor."""
    h, w = size
    m = np.full(size, RLB_BACKGROUND_HANDLE, np.int64)
    m[h // 4 : h // 4 + 6, 2 + k : 8 + k] = RLB_CUP_HANDLE
    m[h - 8 : h - 3, w - 8 : w - 3] = RLB_DISTRACTOR_HANDLE
    return m


def _rlbench_classes():
    """Modules named like RLBench's, holding its Demo and Observation; present only while writing."""
    import sys
    import types

    class Observation:
        def __init__(self, **kw):
            self.__dict__.update(kw)

    class Demo:
        def __init__(self, observations, random_seed=None, num_reset_attempts=None):
            self._observations = observations
            self.random_seed = random_seed
            self.num_reset_attempts = num_reset_attempts

    mods = {
        name: types.ModuleType(name)
        for name in ("rlbench", "rlbench.demo", "rlbench.backend", "rlbench.backend.observation")
    }
    Observation.__module__, Observation.__qualname__ = "rlbench.backend.observation", "Observation"
    Demo.__module__, Demo.__qualname__ = "rlbench.demo", "Demo"
    mods["rlbench.backend.observation"].Observation = Observation
    mods["rlbench.demo"].Demo = Demo
    return mods, sys.modules, Demo, Observation


def make_rlbench_task(
    root: str | Path,
    variations: int = 2,
    episodes: int = 2,
    frames: int = 5,
    size: tuple[int, int] = (32, 32),
    cameras: tuple[str, ...] = ("front", "wrist"),
) -> Path:
    """An RLBench task folder as tools/dataset_generator.py writes it.

    Global episode e = variation * episodes + m: frames expected_frame(e, k) (wrist: its negative),
    joints rlb_joints(e, k), gripper_open rlb_gripper_open(k), gripper_pose rlb_pose(e, k), masks
    rlb_handles(e, k) coded R + 256 G + 65536 B. The pickles name rlbench.demo.Demo and
    rlbench.backend.observation.Observation, importable only while this function runs.
    """
    import pickle

    from PIL import Image

    root = Path(root)
    mods, sysmods, Demo, Observation = _rlbench_classes()
    sysmods.update(mods)
    try:
        for v in range(variations):
            var = root / f"variation{v}"
            (var / "episodes").mkdir(parents=True, exist_ok=True)
            with open(var / "variation_descriptions.pkl", "wb") as fh:
                pickle.dump([f"pick up the red cup (variation {v})", "grasp the red cup"], fh)
            for m in range(episodes):
                e = v * episodes + m
                ep = var / "episodes" / f"episode{m}"
                obs = []
                for k in range(frames):
                    for cam in cameras:
                        for kind in ("rgb", "mask", "depth"):
                            (ep / f"{cam}_{kind}").mkdir(parents=True, exist_ok=True)
                        img = expected_frame(e, k, size)
                        Image.fromarray(img if cam == "front" else 255 - img).save(
                            ep / f"{cam}_rgb" / f"{k}.png"
                        )
                        hm = rlb_handles(e, k, size)
                        rgb = np.stack([hm % 256, (hm // 256) % 256, hm // 65536], axis=-1).astype(np.uint8)
                        Image.fromarray(rgb).save(ep / f"{cam}_mask" / f"{k}.png")
                        Image.fromarray(np.zeros((*size, 3), np.uint8)).save(ep / f"{cam}_depth" / f"{k}.png")
                    obs.append(
                        Observation(
                            front_rgb=None,
                            front_mask=None,
                            joint_positions=rlb_joints(e, k),
                            joint_velocities=np.zeros(7),
                            gripper_open=rlb_gripper_open(k),
                            gripper_pose=rlb_pose(e, k),
                            gripper_joint_positions=np.array([0.04, 0.04]),
                            task_low_dim_state=np.zeros(3),
                            misc={"front_camera_near": 0.01},
                        )
                    )
                with open(ep / "low_dim_obs.pkl", "wb") as fh:
                    pickle.dump(Demo(obs, random_seed=e), fh)
    finally:
        for name in mods:
            sysmods.pop(name, None)
    return root


@contextlib.contextmanager
def tcp_cluster(
    tmp: Path,
    workers: int = 2,
    cwd: Path | None = None,
    preload: Path | None = None,
    worker_args: Sequence[Sequence[str]] = (),
):
    """A real `dask scheduler` and `workers` `dask worker` processes on 127.0.0.1 (one thread each,
    each under dask's nanny, which restarts a worker that dies); yields the scheduler's tcp://
    address. `cwd`: the workers' working directory, with their own temporary folder under it (no
    folder shared with the client but what a test passes them). `preload`: a Python file each
    worker runs at start (dask's --preload), e.g. to make a task wait for a kill. `worker_args`: extra
    `dask worker` arguments of worker i, e.g. ["--resources", "GPU=1"]."""
    import json
    import subprocess
    import sys

    from distributed import Client

    tmp.mkdir(parents=True, exist_ok=True)
    info = tmp / "scheduler.json"
    env = dict(os.environ)
    worker_env = dict(env)
    if cwd is not None:
        (cwd / "tmp").mkdir(parents=True, exist_ok=True)
        worker_env.update(TMPDIR=str(cwd / "tmp"), TEMP=str(cwd / "tmp"), TMP=str(cwd / "tmp"))
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    scheduler = [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0"]
    procs = [
        subprocess.Popen([*scheduler, "--no-dashboard", "--scheduler-file", str(info)], env=env, **quiet)
    ]
    try:
        for _ in range(workers):
            worker = [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(info)]
            if preload is not None:
                worker += ["--preload", str(preload)]
            if len(procs) - 1 < len(worker_args):
                worker += list(worker_args[len(procs) - 1])
            local = (cwd or tmp) / "workers"
            log = open(tmp / f"worker-{len(procs)}.log", "wb")  # noqa: SIM115 (closed with the process)
            procs.append(
                subprocess.Popen(
                    [*worker, "--nthreads", "1", "--no-dashboard", "--local-directory", str(local)],
                    env=worker_env,
                    cwd=cwd,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
            log.close()
        with Client(scheduler_file=str(info), timeout="300s") as client:
            client.wait_for_workers(workers, timeout=300)
        yield json.loads(info.read_text())["address"]
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=60)


_BUILT_ONCE: dict[str, Path] = {}


def build_tiny_once(tmp_path_factory, tiny_lerobot: Path, name: str) -> Path:
    """`build_tiny` into store `name` once per test session, whichever test directory asks first
    (fixtures of several modules share it). Read it only; copy it to change it."""
    if name not in _BUILT_ONCE:
        _BUILT_ONCE[name] = build_tiny(tmp_path_factory, tiny_lerobot, name)[0]
    return _BUILT_ONCE[name]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def moto_s3(monkeypatch, tmp: Path, bucket: str = "soft-test"):
    """moto's S3 server on 127.0.0.1 with one empty bucket; the standard AWS variables (set through
    `monkeypatch`) point at it. Yields the bucket's name. moto keeps its buckets in the process, from
    one server to the next: the server is reset first, so no object of an earlier test is there."""
    import urllib.request

    import boto3  # a dev dependency (pyproject): missing, the S3 tests fail rather than skip unseen
    from moto.server import ThreadedMotoServer

    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    try:
        urllib.request.urlopen(urllib.request.Request(f"{endpoint}/moto-api/reset", method="POST")).close()
        for k, v in {
            "AWS_ENDPOINT_URL": endpoint,
            "AWS_ALLOW_HTTP": "1",
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_REGION": "us-east-1",
            "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_CONFIG_FILE": str(tmp / "no-aws-config"),
            "AWS_SHARED_CREDENTIALS_FILE": str(tmp / "no-aws-credentials"),
        }.items():
            monkeypatch.setenv(k, v)
        monkeypatch.delenv("AWS_PROFILE", raising=False)
        monkeypatch.delenv("AWS_SESSION_TOKEN", raising=False)
        boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1").create_bucket(Bucket=bucket)
        yield bucket
    finally:
        server.stop()


def toy_build(
    writer,
    stage: str,
    fp: str,
    value: int,
    chunks=(0, 1, 2),
    every=2,
    seconds=None,
    inputs=(),
):
    """A toy stage on an Icechunk writer (`VersionedWriter`): group `stage` with an array `x` of 6
    values, chunk c (2 values) written as `value + c` through its own fork, merged in batches."""
    from pipeline.store import open_root

    build = writer.begin_build(stage, fp, [stage], inputs=inputs)

    def create(session):
        g = open_root(session, "a")
        g.create_array(f"{stage}/x", shape=(6,), chunks=(2,), dtype="i4", fill_value=-1)

    writer.write_build(build, create, "create")
    committer = writer.committer(build, every=every, seconds=seconds)
    forks = {c: committer.fork() for c in chunks if c not in build.done}
    for c, fork in forks.items():
        open_root(fork, "r+")[f"{stage}/x"][2 * c : 2 * c + 2] = value + c
        committer.add(c, fork)
    committer.flush()
    return build
