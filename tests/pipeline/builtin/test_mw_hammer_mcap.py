import numpy as np
import pytest
import zarr

from pipeline.builtin import generate
from pipeline.builtin.writer import GT_STORE

pytestmark = pytest.mark.integration


def test_mcap_episodes_match_the_lerobot_ones(builtin_root, hammer_ds):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    root = generate("mw_hammer_mcap", builtin_root / "mw_hammer_mcap", episodes=2, seed=0, progress=False)
    files = sorted(root.glob("*.mcap"))
    assert [f.name for f in files] == ["episode_000000.mcap", "episode_000001.mcap"]
    gt_mcap = zarr.open_group(str(root / GT_STORE), mode="r")
    gt_lr = zarr.open_group(str(hammer_ds / GT_STORE), mode="r")
    assert np.array_equal(gt_mcap["masks"][:], gt_lr["masks"][:])  # same seed -> same episodes

    with open(files[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {
            c.topic: (c.message_encoding, summary.schemas[c.schema_id].name)
            for c in summary.channels.values()
        }
        assert topics["/camera/image"] == ("protobuf", "foxglove.CompressedImage")
        assert topics["/action"][0] == "json" and topics["/state"][0] == "json"
        n0 = int((gt_lr["episode_index"][:] == 0).sum())
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
        assert counts == {"/camera/image": n0, "/action": n0, "/state": n0}
        _, _, _, img = next(reader.iter_decoded_messages(topics=["/camera/image"]))
        assert img.format == "png" and len(img.data) > 1000

    from pipeline.sources import make_source

    src = make_source(
        "mcap",
        {
            "path": str(root),
            "image_topic": "/camera/image",
            "action_topic": "/action",
            "state_topic": "/state",
        },
    )
    index = src.scan()
    assert index.n_frames == gt_lr["masks"].shape[0] and index.dropped_frames == 0
    frames = src.read(0, 3)
    assert frames["image"].shape == (3, 224, 224, 3) and frames["action"].shape == (3, 4)
    lerobot = make_source("lerobot", {"root": str(hammer_ds)})
    lerobot.scan()
    assert np.array_equal(frames["image"], lerobot.read(0, 3)["image"])  # both lossless
    # a second call reuses the finished dataset
    assert generate("mw_hammer_mcap", root, episodes=2, seed=0, progress=False) == root
