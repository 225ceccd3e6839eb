"""The ground-truth sidecar the built-in generators write beside their data:
``<root>/soft_ground_truth.zarr`` with ``masks`` (F, H, W) u8, row i = the dataset's global frame i
(episodes in order), and attrs ``names`` = {"1": "hammer", ...}. The LeRobot and MCAP sources
ingest it as ground truth."""

from __future__ import annotations

from pathlib import Path

from pipeline.sources.base import SourceError

GT_SIDECAR = "soft_ground_truth.zarr"


def open_ground_truth(root: Path):
    """(masks zarr array, {id: name}) from the sidecar, or None when there is none."""
    path = Path(root) / GT_SIDECAR
    if not path.exists():
        return None
    import zarr

    try:
        group = zarr.open_group(str(path), mode="r")
        masks = group["masks"]
    except Exception as e:
        raise SourceError(f"{path}: ground-truth sidecar cannot be opened ({type(e).__name__}: {e})") from e
    raw = dict(group.attrs).get("names") or dict(masks.attrs).get("names") or {}
    names = {int(k): str(v) for k, v in raw.items()}
    return masks, names
