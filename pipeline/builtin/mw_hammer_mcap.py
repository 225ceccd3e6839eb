"""The mw_hammer demonstrations (same seed -> the same episodes) written as MCAP files.

One file per episode, ``<root>/episode_000000.mcap`` ..., each with three channels;
every frame t logs, at log_time = publish_time = t / 80 s (ns):

- ``/state``: JSON (schema encoding ``jsonschema``), ``{"data": [hand_x, hand_y, hand_z, gripper_open]}``
- ``/action``: JSON, ``{"data": [dx, dy, dz, grip]}`` (the expert action taken at frame t)
- ``/camera/image``: protobuf ``foxglove.CompressedImage`` (format ``png``: lossless, so
  the frames a policy trains on equal the simulator's renders at rollout; frame_id
  ``camera``, timestamp = log time)

State and action are logged just before the image of the same time stamp, so a
reader that pairs each image with the latest action/state at or before it gets
frame t's values. Channel metadata ``names`` lists the vector entries.
The GT sidecar ``<root>/soft_ground_truth.zarr`` (as for mw_hammer) indexes
frames by their position in the concatenation of the files in name order.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from pipeline.builtin import mw_hammer, mw_hammer_files, writer

NAME = "mw_hammer_mcap"
DEFAULTS = dict(mw_hammer.DEFAULTS)
IMAGE_TOPIC, ACTION_TOPIC, STATE_TOPIC = "/camera/image", "/action", "/state"
_VECTOR_SCHEMA = json.dumps(
    {
        "type": "object",
        "properties": {"data": {"type": "array", "items": {"type": "number"}}},
        "required": ["data"],
    }
).encode()


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def write_episode(path: Path, item: writer.Item, fps: int = mw_hammer.FPS) -> None:
    """One episode as an MCAP file (written to a temp name, then renamed)."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import CompressionType, Writer
    from mcap_protobuf.schema import build_file_descriptor_set

    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="soft-features builtin")
        img_schema = w.register_schema(
            name=CompressedImage.DESCRIPTOR.full_name,
            encoding="protobuf",
            data=build_file_descriptor_set(CompressedImage).SerializeToString(),
        )
        vec_schema = w.register_schema(name="soft.Vector", encoding="jsonschema", data=_VECTOR_SCHEMA)
        img_ch = w.register_channel(topic=IMAGE_TOPIC, message_encoding="protobuf", schema_id=img_schema)
        act_ch = w.register_channel(
            topic=ACTION_TOPIC,
            message_encoding="json",
            schema_id=vec_schema,
            metadata={"names": json.dumps(list(mw_hammer.ACTION_NAMES))},
        )
        st_ch = w.register_channel(
            topic=STATE_TOPIC,
            message_encoding="json",
            schema_id=vec_schema,
            metadata={"names": json.dumps(list(mw_hammer.STATE_NAMES))},
        )
        for t in range(len(item.images)):
            ns = round(t * 1e9 / fps)
            for ch, vec in ((st_ch, item.states[t]), (act_ch, item.actions[t])):
                data = json.dumps({"data": [float(v) for v in vec]}).encode()
                w.add_message(ch, log_time=ns, data=data, publish_time=ns, sequence=t)
            msg = CompressedImage(frame_id="camera", format="png", data=_png(item.images[t]))
            msg.timestamp.FromNanoseconds(ns)
            w.add_message(img_ch, log_time=ns, data=msg.SerializeToString(), publish_time=ns, sequence=t)
        w.finish()
    tmp.replace(path)


def write_all(stage: Path, items, spec: writer.Spec, frames: int) -> dict:
    """One MCAP file per episode, and the GT sidecar indexed over the files in name order."""
    gt = None
    for ep, item in enumerate(items):
        write_episode(stage / f"episode_{ep:06d}.mcap", item)
        gt = gt or writer.GroundTruthWriter(stage / writer.GT_STORE, spec, frames, item)
        gt.append(ep, item)
    return {"topics": {"image": IMAGE_TOPIC, "action": ACTION_TOPIC, "state": STATE_TOPIC}}


def generate(
    root: Path, *, seed: int = 0, episodes: int = 10, progress: bool = True, force: bool = False
) -> Path:
    """Simulate like mw_hammer (resumable cache), then write one MCAP file per successful episode."""
    return mw_hammer_files.generate(
        NAME, root, write_all, seed=seed, episodes=episodes, progress=progress, force=force
    )
