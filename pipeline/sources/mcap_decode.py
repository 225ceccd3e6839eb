"""Decoding MCAP messages into images and vectors, independent of any file layout.

Kept apart from mcap.py so `soft inspect` and the source share one notion of
which schemas are images and how a message becomes an action/state vector.
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Callable
from typing import Any

import numpy as np

from pipeline.sources.base import SourceError

COMPRESSED_IMAGE = (
    "foxglove.CompressedImage",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/CompressedImage",
)
RAW_IMAGE = ("foxglove.RawImage", "sensor_msgs/msg/Image", "sensor_msgs/Image")
IMAGE_SCHEMAS = COMPRESSED_IMAGE + RAW_IMAGE
RAW_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "8UC3")
COMPRESSED_FORMATS = ("jpeg", "jpg", "png")


def schema_name(schema) -> str:
    return schema.name if schema is not None else ""


def is_image_schema(name: str) -> bool:
    return name in IMAGE_SCHEMAS


class MessageDecoder:
    """Decodes raw message bytes per channel (protobuf, ROS 2 cdr, JSON), caching one decoder per channel."""

    def __init__(self) -> None:
        from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        self._factories = (ProtobufFactory(), Ros2Factory())
        self._cache: dict[tuple[int, int], Callable[[bytes], Any]] = {}

    def decoder(self, schema, channel) -> Callable[[bytes], Any]:
        key = (id(schema), channel.id)
        fn = self._cache.get(key)
        if fn is None:
            if channel.message_encoding == "json":
                fn = json.loads
            else:
                fn = None
                for factory in self._factories:
                    fn = factory.decoder_for(channel.message_encoding, schema)
                    if fn is not None:
                        break
                if fn is None:
                    raise SourceError(
                        f"topic {channel.topic!r}: no decoder for message encoding "
                        f"{channel.message_encoding!r} with schema {schema_name(schema)!r} "
                        "(supported: protobuf, cdr (ROS 2), json)"
                    )
            self._cache[key] = fn
        return fn

    def decode(self, schema, channel, message) -> Any:
        return self.decoder(schema, channel)(message.data)


def image_format(msg: Any, name: str) -> str:
    """The encoding (raw) or format (compressed) string a message declares."""
    if name in COMPRESSED_IMAGE:
        return str(_get(msg, "format") or "")
    return str(_get(msg, "encoding") or "")


def check_image_format(fmt: str, name: str) -> str | None:
    """None when `fmt` is readable, else a message saying what is supported."""
    if name in COMPRESSED_IMAGE:
        low = fmt.lower()
        if low == "" or any(f in low for f in COMPRESSED_FORMATS):
            return None
        return f"unknown compressed image format {fmt!r} (supported: jpeg, png)"
    if fmt in RAW_ENCODINGS:
        return None
    return f"unknown raw image encoding {fmt!r} (supported: {', '.join(RAW_ENCODINGS)})"


def image_size(msg: Any, name: str) -> tuple[int, int]:
    """(H, W) without decoding pixels (compressed: the file header only)."""
    if name in COMPRESSED_IMAGE:
        from PIL import Image

        with Image.open(io.BytesIO(bytes(_get(msg, "data")))) as im:
            return im.height, im.width
    return int(_get(msg, "height")), int(_get(msg, "width"))


def decode_image(msg: Any, name: str) -> np.ndarray:
    """RGB (H,W,3) u8 from a CompressedImage / RawImage / sensor_msgs Image message."""
    if name in COMPRESSED_IMAGE:
        from PIL import Image

        with Image.open(io.BytesIO(bytes(_get(msg, "data")))) as im:
            return np.asarray(im.convert("RGB"))
    h, w = int(_get(msg, "height")), int(_get(msg, "width"))
    enc = str(_get(msg, "encoding"))
    step = int(_get(msg, "step") or 0)
    data = _get(msg, "data")
    buf = np.frombuffer(data if isinstance(data, bytes | bytearray | memoryview) else bytes(data), np.uint8)
    ch = {"rgb8": 3, "bgr8": 3, "8UC3": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1}.get(enc)
    if ch is None:
        raise SourceError(check_image_format(enc, name))
    step = step or w * ch
    if buf.size < h * step or step < w * ch:
        raise SourceError(
            f"raw image {w}x{h} {enc} step {step} needs {h * step} bytes, message has {buf.size}"
        )
    img = buf[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if enc in ("bgr8", "8UC3"):
        img = img[..., ::-1]
    elif enc == "bgra8":
        img = img[..., [2, 1, 0]]
    elif enc == "rgba8":
        img = img[..., :3]
    elif ch == 1:
        img = np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)


def _get(msg: Any, name: str) -> Any:
    if isinstance(msg, dict):
        return msg.get(name)
    return getattr(msg, name, None)


def _fields(msg: Any) -> list[str]:
    if isinstance(msg, dict):
        return list(msg)
    if hasattr(msg, "DESCRIPTOR"):
        return [f.name for f in msg.DESCRIPTOR.fields]
    if dataclasses.is_dataclass(msg):  # rosbags' deserialised messages
        return [f.name for f in dataclasses.fields(msg)]
    return list(getattr(msg, "__slots__", ()))


def _time_ns(stamp: Any) -> int | None:
    """ROS 2 builtin_interfaces/Time (sec, nanosec) or protobuf Timestamp (seconds, nanos) in ns."""
    if stamp is None:
        return None
    sec = _get(stamp, "sec")
    if sec is not None:
        return int(sec) * 1_000_000_000 + int(_get(stamp, "nanosec") or 0)
    sec = _get(stamp, "seconds")
    if sec is not None:
        return int(sec) * 1_000_000_000 + int(_get(stamp, "nanos") or 0)
    return None


def message_stamp(msg: Any) -> int | None:
    """The time a message says it describes (ns): `header.stamp` (ROS 2) or `timestamp` (foxglove).

    None when it has none, or a zero stamp (an unset header), so the log time is used.
    """
    header = _get(msg, "header") if not isinstance(msg, list) else None
    t = _time_ns(_get(header, "stamp")) if header is not None else None
    if t is None and not isinstance(msg, list):
        t = _time_ns(_get(msg, "timestamp"))
    return t or None


def _numbers(value: Any) -> list[float] | None:
    """A number or a flat sequence of numbers as a list, else None."""
    if isinstance(value, bool):
        return [float(value)]
    if isinstance(value, int | float | np.number):
        return [float(value)]
    if isinstance(value, bytes | str):
        return None
    if isinstance(value, np.ndarray):
        return value.astype(np.float64).ravel().tolist() if value.dtype.kind in "biuf" else None
    try:
        items = list(value)
    except TypeError:
        return None
    if all(isinstance(v, int | float | np.number) and not isinstance(v, bool) for v in items):
        return [float(v) for v in items]
    return None


_SKIP_FIELDS = {"header", "timestamp", "stamp", "name", "frame_id"}


def _flatten(msg: Any, depth: int = 0) -> list[float]:
    nums = _numbers(msg)
    if nums is not None:
        return nums
    if depth > 6:
        return []
    out: list[float] = []
    if isinstance(msg, list | tuple):
        for item in msg:
            out.extend(_flatten(item, depth + 1))
        return out
    for f in _fields(msg):
        if f in _SKIP_FIELDS:
            continue
        out.extend(_flatten(_get(msg, f), depth + 1))
    return out


def to_vector(msg: Any, field: str | None = None) -> np.ndarray:
    """An action/state vector from a message.

    With `field` (dotted path, e.g. "velocity" or "twist.linear"), that field.
    Otherwise well-known layouts: JointState -> position; foxglove JointStates ->
    each joint's position; *MultiArray / JSON {"data": [...]} -> data; Twist ->
    linear xyz + angular xyz; a JSON list -> itself; anything else -> every
    numeric field in declaration order (header/timestamps left out).
    """
    if field:
        value = msg
        for part in field.split("."):
            if value is None:
                break
            value = _get(value, part)
        if value is None:
            raise SourceError(f"field {field!r} not in message (fields: {_fields(msg)})")
        return np.asarray(_flatten(value), np.float64)
    if isinstance(msg, list):
        return np.asarray(_flatten(msg), np.float64)
    names = _fields(msg)
    if "joints" in names:
        return np.asarray([float(_get(j, "position")) for j in _get(msg, "joints")], np.float64)
    for key in ("position", "data", "action", "state", "values"):
        if key in names:
            nums = _numbers(_get(msg, key))
            if nums is not None:
                return np.asarray(nums, np.float64)
    if "linear" in names and "angular" in names:
        lin, ang = _get(msg, "linear"), _get(msg, "angular")
        return np.asarray([_get(v, a) for v in (lin, ang) for a in "xyz"], np.float64)
    return np.asarray(_flatten(msg), np.float64)
