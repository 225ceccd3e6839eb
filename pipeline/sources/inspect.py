"""What is in a recording: topics, types, message counts and rates (MCAP, ROS 2 and ROS 1 bags),
features and episodes (LeRobot), or demos, keys, cameras and filters (robomimic HDF5, diffusion_policy
replay buffers).

For MCAP files with a summary, log times come from the message index records
next to each chunk, so no chunk is decompressed; files without a summary are
read linearly. Bags in sqlite3 storage or compressed are read with rosbags
(no message is deserialised).

Per episode, the report also gives the measured log-time offsets from each
image frame to the next and the previous message of every other topic, so a
user can check the pairing rules (`action_align`, `state_align`,
`tolerance_s`) against the recording before building a store.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.sources.align import align
from pipeline.sources.base import SourceError
from pipeline.sources.mcap import _bag_info, _bag_reader, episode_files, linear_survey, read_by_rosbags
from pipeline.sources.mcap_decode import is_image_schema


@dataclass
class TopicInfo:
    topic: str
    schema: str
    encoding: str
    count: int
    rate_hz: float | None  # None when there are fewer than two messages or no log times
    first_s: float | None = None  # seconds after the file's first message
    last_s: float | None = None
    image: bool = False


@dataclass
class FileReport:
    path: str
    indexed: bool  # read through summary and message indexes
    duration_s: float
    topics: list[TopicInfo] = field(default_factory=list)
    error: str | None = None  # truncation or corruption met while reading


def _rate(times: np.ndarray) -> float | None:
    if len(times) < 2 or times[-1] <= times[0]:
        return None
    return float((len(times) - 1) / ((times[-1] - times[0]) / 1e9))


@dataclass
class PairingOffsets:
    """Log-time offsets (ms) from the episode's image frames to another topic's messages."""

    topic: str
    next_median_ms: float | None  # to the first message at or after each frame
    next_max_ms: float | None
    previous_median_ms: float | None  # from the last message at or before each frame
    previous_max_ms: float | None
    frames_without_next: int
    frames_without_previous: int


def pairing_offsets(frames: np.ndarray, others: dict[str, np.ndarray]) -> list[PairingOffsets]:
    """Per topic, the offsets the `next` and `previous` pairing rules would use, without a tolerance."""
    no_limit = np.iinfo(np.int64).max
    out = []
    for topic, t in sorted(others.items()):
        if len(t) == 0 or len(frames) == 0:
            continue
        none = np.zeros((len(t), 0))
        _, has_next, to_next = align(frames, t, none, "next", no_limit)
        _, has_prev, to_prev = align(frames, t, none, "previous", no_limit)
        nxt, prev = to_next[has_next] / 1e6, -to_prev[has_prev] / 1e6
        out.append(
            PairingOffsets(
                topic,
                float(np.median(nxt)) if nxt.size else None,
                float(np.max(nxt)) if nxt.size else None,
                float(np.median(prev)) if prev.size else None,
                float(np.max(prev)) if prev.size else None,
                int((~has_next).sum()),
                int((~has_prev).sum()),
            )
        )
    return out


def inspect_bag(bag: Path) -> tuple[FileReport, dict[str, np.ndarray]]:
    """A bag that rosbags reads (ROS 2 sqlite3 storage or compressed; ROS 1): topics, counts, rates
    from log times."""
    ros1 = bag.suffix == ".bag"
    info = {"storage_identifier": "ROS 1"} if ros1 else _bag_info(bag)
    try:
        with _bag_reader(bag) as reader:
            schema_enc = {c.topic: (c.msgtype, "ros1" if ros1 else "cdr") for c in reader.connections}
            times: dict[str, list[int]] = {t: [] for t in schema_enc}
            for conn, t, _ in reader.messages():
                times[conn.topic].append(int(t))
        error = None
    except Exception as e:
        kind = "ROS 1" if ros1 else "ROS 2"
        schema_enc, times, error = {}, {}, f"unreadable {kind} bag ({type(e).__name__}: {e})"
    per_topic = {k: np.sort(np.asarray(v, np.int64)) for k, v in times.items()}
    storage = str(info.get("storage_identifier") or "?")
    mode = info.get("compression_mode") or ""
    label = f"{bag} [{storage}{', ' + str(info.get('compression_format')) + ' per ' + mode if mode else ''}]"
    return _report(label, True, schema_enc, per_topic, error), per_topic


def _report(path: str, indexed: bool, schema_enc, per_topic, error) -> FileReport:
    all_t = [t for t in per_topic.values() if len(t)]
    t0 = min(int(t[0]) for t in all_t) if all_t else 0
    t1 = max(int(t[-1]) for t in all_t) if all_t else 0
    topics = []
    for topic in sorted(schema_enc):
        s, enc = schema_enc[topic]
        t = per_topic.get(topic, np.zeros(0, np.int64))
        topics.append(
            TopicInfo(
                topic=topic,
                schema=s,
                encoding=enc,
                count=len(t),
                rate_hz=_rate(t),
                first_s=(int(t[0]) - t0) / 1e9 if len(t) else None,
                last_s=(int(t[-1]) - t0) / 1e9 if len(t) else None,
                image=is_image_schema(s),
            )
        )
    return FileReport(path, indexed, (t1 - t0) / 1e9, topics, error)


def inspect_mcap_file(path: Path) -> FileReport:
    return _survey_mcap(path)[0]


def _survey_mcap(path: Path) -> tuple[FileReport, dict[str, np.ndarray]]:
    from mcap.records import MessageIndex
    from mcap.stream_reader import StreamReader

    from pipeline.sources.mcap import _File

    try:
        f = _File(path)
    except SourceError as e:
        return FileReport(str(path), False, 0.0, [], str(e)), {}
    with f:
        if f.summary is None:
            found, times, error = linear_survey(path)
            if error:
                error = f"truncated or corrupt MCAP: linear read stopped ({error})"
            per_topic = {t: np.sort(np.asarray(times.get(t, []), np.int64)) for t in found}
            schema_enc = found
            indexed = False
        else:
            summary = f.summary
            per_channel: dict[int, list[int]] = {cid: [] for cid in summary.channels}
            have_index = True
            for ci in summary.chunk_indexes:
                if not ci.message_index_offsets:
                    have_index = False
                    break
                for cid, off in ci.message_index_offsets.items():
                    f.fh.seek(off)
                    rec = next(StreamReader(f.fh, skip_magic=True).records)
                    if isinstance(rec, MessageIndex):
                        per_channel.setdefault(cid, []).extend(t for t, _ in rec.records)
            if not have_index:  # no message indexes: iterate (decompresses chunks, no decoding)
                per_channel = {cid: [] for cid in summary.channels}
                for _, channel, message in f.reader.iter_messages():
                    per_channel[channel.id].append(message.log_time)
            per_topic, schema_enc = {}, {}
            for cid, ch in summary.channels.items():
                sch = summary.schemas.get(ch.schema_id)
                schema_enc[ch.topic] = (sch.name if sch else "", ch.message_encoding)
                prev = per_topic.get(ch.topic, np.zeros(0, np.int64))
                per_topic[ch.topic] = np.sort(
                    np.concatenate([prev, np.asarray(per_channel.get(cid, []), np.int64)])
                )
            indexed, error = True, None
    return _report(str(path), indexed, schema_enc, per_topic, error), per_topic


def inspect_lerobot(root: Path) -> dict:
    info = json.loads((root / "meta" / "info.json").read_text())
    feats = {
        k: {"dtype": v.get("dtype"), "shape": v.get("shape")} for k, v in info.get("features", {}).items()
    }
    return {
        "kind": "lerobot",
        "path": str(root),
        "codebase_version": info.get("codebase_version"),
        "fps": info.get("fps"),
        "episodes": info.get("total_episodes"),
        "frames": info.get("total_frames"),
        "features": feats,
        "cameras": [k for k, v in feats.items() if v["dtype"] in ("video", "image")],
    }


def _shape_of(node) -> dict:
    return {"dtype": str(node.dtype), "shape": list(node.shape[1:])}


def inspect_hdf5(path: Path) -> dict:
    """A robomimic-layout file (or a directory of them): per file its demos, frames, env, filters; the
    first demo's keys with their per-frame shape, which of them are cameras and segmentations."""
    import h5py

    from pipeline.sources.hdf5 import demo_names, file_fps, file_task, hdf5_files, image_keys, open_file

    files, keys, cameras = [], {}, []
    for p in hdf5_files(path):
        with open_file(p) as f:
            names = demo_names(f, p)
            lengths = [
                int(f["data"][n]["actions"].shape[0]) if "actions" in f["data"][n] else 0 for n in names
            ]
            files.append(
                {
                    "path": str(p),
                    "demos": len(names),
                    "frames": int(sum(lengths)),
                    "task": file_task(f),
                    "fps": file_fps(f),
                    "filters": {k: len(v) for k, v in f["mask"].items()} if "mask" in f else {},
                }
            )
            if not keys:
                demo = f["data"][names[0]]

                def add(key: str, node) -> None:  # visititems stops at a callback that returns a value
                    if isinstance(node, h5py.Dataset):
                        keys[key] = _shape_of(node)

                demo.visititems(add)
                cameras = image_keys(demo)
    segs = sorted(k for k in keys if "_segmentation" in k)
    return {
        "kind": "hdf5",
        "path": str(path),
        "files": files,
        "keys": keys,
        "cameras": cameras,
        "segmentations": segs,
    }


def inspect_replay_buffer(path: Path) -> dict:
    """A diffusion_policy replay buffer: episodes, frames, and the data/ arrays with their per-frame shape."""
    from pipeline.sources.replay_buffer import episode_ends, open_replay_buffer

    root = open_replay_buffer(path)
    ends = episode_ends(root, path)
    arrays = {f"data/{k}": _shape_of(root["data"][k]) for k in sorted(root["data"].array_keys())}
    lengths = np.diff(np.concatenate([[0], ends]))
    return {
        "kind": "replay_buffer",
        "path": str(path),
        "zarr_format": root.metadata.zarr_format,
        "episodes": len(ends),
        "frames": int(ends[-1]),
        "episode_frames": {
            "min": int(lengths.min()),
            "median": float(np.median(lengths)),
            "max": int(lengths.max()),
        },
        "arrays": arrays,
        "cameras": [
            k
            for k, v in arrays.items()
            if v["dtype"] == "uint8" and len(v["shape"]) == 3 and v["shape"][-1] == 3
        ],
    }


def is_replay_buffer(path: Path) -> bool:
    return path.suffix == ".zip" or (path / "meta" / "episode_ends").exists()


def is_hdf5(path: Path) -> bool:
    from pipeline.sources.hdf5 import SUFFIXES

    return path.suffix in SUFFIXES or (path.is_dir() and any(p.suffix in SUFFIXES for p in path.iterdir()))


def inspect_path(path: str | Path) -> dict:
    """A JSON-able report of a LeRobot root, an MCAP file, a ROS 2 bag directory, a ROS 1 bag, a
    directory of them, a robomimic HDF5 file (or a directory of them) or a replay buffer."""
    path = Path(path).expanduser()
    if (path / "meta" / "info.json").is_file():
        return inspect_lerobot(path)
    if path.exists() and is_replay_buffer(path):
        return inspect_replay_buffer(path)
    if path.exists() and is_hdf5(path):
        return inspect_hdf5(path)
    eps = episode_files(path)
    if not eps:
        raise SourceError(
            f"{path}: neither a LeRobot dataset (meta/info.json), MCAP files / ROS bags, robomimic HDF5 "
            "files nor a replay buffer (meta/episode_ends)"
        )
    episodes = []
    for name, files in eps:
        reports, times = [], {}
        for f in files:
            rep, per_topic = inspect_bag(f) if read_by_rosbags(f) else _survey_mcap(f)
            reports.append(asdict(rep))
            for topic, t in per_topic.items():
                times[topic] = np.concatenate([times.get(topic, np.zeros(0, np.int64)), t])
        images = sorted(t["topic"] for r in reports for t in r["topics"] if t["image"])
        entry = {"name": name, "files": reports}
        if images:
            frames = np.sort(times[images[0]])
            others = {k: np.sort(v) for k, v in times.items() if k != images[0]}
            entry["pairing"] = {
                "image_topic": images[0],
                "topics": [asdict(o) for o in pairing_offsets(frames, others)],
            }
        episodes.append(entry)
    return {"kind": "mcap", "path": str(path), "episodes": episodes}


def format_report(report: dict) -> str:
    """The report as text tables, one per file."""
    if report["kind"] == "lerobot":
        lines = [
            f"{report['path']}: LeRobot {report['codebase_version']}, {report['episodes']} episodes, "
            f"{report['frames']} frames at {report['fps']} fps",
            f"  cameras: {', '.join(report['cameras']) or '(none)'}",
        ]
        for k, v in report["features"].items():
            lines.append(f"  {k:<36} {v['dtype']:<8} {v['shape']}")
        return "\n".join(lines)
    if report["kind"] == "hdf5":
        lines = []
        for f in report["files"]:
            filters = ", ".join(f"{k} ({n})" for k, n in f["filters"].items()) or "none"
            fps = f"{f['fps']:g} Hz" if f["fps"] else "rate not stored"
            lines.append(f"{f['path']}: robomimic HDF5, {f['demos']} demos, {f['frames']} frames, {fps}")
            lines.append(f"  task: {f['task'] or '-'}; filters: {filters}")
        lines.append(f"  cameras: {', '.join(report['cameras']) or '(none: low-dim only)'}")
        lines.append(f"  segmentations: {', '.join(report['segmentations']) or '(none)'}")
        lines += [f"  {k:<44} {v['dtype']:<8} {v['shape']}" for k, v in report["keys"].items()]
        return "\n".join(lines)
    if report["kind"] == "replay_buffer":
        e = report["episode_frames"]
        lines = [
            f"{report['path']}: replay buffer (zarr v{report['zarr_format']}), {report['episodes']} episodes, "
            f"{report['frames']} frames (per episode {e['min']} / {e['median']:g} / {e['max']}, min / median / max)",
            f"  cameras: {', '.join(report['cameras']) or '(none)'}",
        ]
        lines += [f"  {k:<36} {v['dtype']:<8} {v['shape']}" for k, v in report["arrays"].items()]
        return "\n".join(lines)
    lines = []
    for ep in report["episodes"]:
        for f in ep["files"]:
            how = "indexed" if f["indexed"] else "no summary, read linearly"
            lines.append(f"{f['path']}  ({how}, {f['duration_s']:.2f} s)")
            if f["error"]:
                lines.append(f"  ! {f['error']}")
            w = max([len(t["topic"]) for t in f["topics"]] + [5])
            ws = max([len(t["schema"]) for t in f["topics"]] + [4])
            lines.append(f"  {'topic':<{w}}  {'type':<{ws}}  {'enc':<8} {'count':>7} {'rate Hz':>8}")
            for t in f["topics"]:
                rate = f"{t['rate_hz']:.2f}" if t["rate_hz"] else "-"
                mark = "  [image]" if t["image"] else ""
                lines.append(
                    f"  {t['topic']:<{w}}  {t['schema']:<{ws}}  {t['encoding']:<8} {t['count']:>7} {rate:>8}{mark}"
                )
        pairing = ep.get("pairing")
        if pairing and pairing["topics"]:
            lines.append(
                f"  pairing with {pairing['image_topic']} frames (log time, ms): median / max to the next "
                "message, and from the previous one"
            )
            w = max(len(o["topic"]) for o in pairing["topics"])

            def ms(v):
                return f"{v:8.1f}" if v is not None else "       -"

            for o in pairing["topics"]:
                lines.append(
                    f"    {o['topic']:<{w}}  next {ms(o['next_median_ms'])} / {ms(o['next_max_ms'])}"
                    f"   previous {ms(o['previous_median_ms'])} / {ms(o['previous_max_ms'])}"
                    f"   frames with none after: {o['frames_without_next']}, before: {o['frames_without_previous']}"
                )
    return "\n".join(lines)
