"""`soft show masks` and the contact sheet: what the discovery stages found, side by side per frame.

One PNG per frame, panels in a row, in the order of schemas.specs.SEGMENTATIONS: the frame;
SOFT's CRF masks (`refine/masks`, captioned SOFT); its patch labels (`cluster/labels`,
upsampled, nearest) and tracks (`track/labels`); the `odin` and `maskcut` baselines' patch
labels; the ground truth when the source has it. Each label map is
drawn over a dimmed copy of the frame, label 0 (background) left uncoloured, with
the object count in the panel's header. A stage that did not run simply has no panel.

Images are composed with numpy and written with Pillow (no matplotlib figure per
frame): the PNG's size is exactly panels x (H, W) plus a header strip, and a contact
sheet of a few dozen frames takes a second or two.

`write_report(store)` is the contact sheet the end of `soft features` writes: a few
frames per episode as such PNGs, and an index.html linking them by episode.
"""

from __future__ import annotations

import argparse
import html
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.specs import GROUND_TRUTH, SEGMENTATIONS

HEADER = 18  # pixels of caption above each panel
GAP = 4  # pixels between panels
ALPHA = 0.55  # label colour weight over the frame
# tab10 without its grey, then tab20's light tints: distinct colours for labels 1..18
PALETTE = np.array(
    [
        (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
        (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207), (174, 199, 232),
        (255, 187, 120), (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148),
        (247, 182, 210), (219, 219, 141), (158, 218, 229),
    ],
    dtype=np.float32,
)  # fmt: skip
# (store array, panel caption); patch-grid arrays are upsampled to the frame
LABEL_PANELS = (*((name, method) for method, name in SEGMENTATIONS.items()), (GROUND_TRUTH, "ground truth"))


@dataclass
class Panel:
    caption: str
    rgb: np.ndarray  # (H, W, 3) uint8


def upsample_labels(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour (gh, gw) -> (H, W): each pixel takes the label of the patch it lies in."""
    gh, gw = labels.shape
    rows = np.minimum(np.arange(size[0]) * gh // size[0], gh - 1)
    cols = np.minimum(np.arange(size[1]) * gw // size[1], gw - 1)
    return labels[rows][:, cols]


def overlay(image: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Label colours blended over a dimmed frame; label 0 shows the dimmed frame only."""
    labels = labels.astype(np.int64)
    if labels.shape != image.shape[:2]:
        labels = upsample_labels(labels, image.shape[:2])
    base = image.astype(np.float32) * 0.6
    colours = PALETTE[(labels - 1) % len(PALETTE)]
    fg = (labels > 0)[..., None]
    out = np.where(fg, (1 - ALPHA) * base + ALPHA * colours, base)
    return np.clip(out, 0, 255).astype(np.uint8)


def n_labels(labels: np.ndarray) -> int:
    return int(np.count_nonzero(np.unique(labels)))


def frame_panels(arrays: dict[str, np.ndarray | None]) -> list[Panel]:
    """The panels of one frame from its arrays (`frames/image` required, the rest optional)."""
    image = arrays["frames/image"]
    panels = [Panel("frame", image)]
    for name, caption in LABEL_PANELS:
        labels = arrays.get(name)
        if labels is not None:
            panels.append(Panel(f"{caption} ({n_labels(labels)})", overlay(image, labels)))
    return panels


def compose(panels: list[Panel], title: str = "") -> np.ndarray:
    """Panels in a row, each under its caption: (HEADER + H, n*W + (n-1)*GAP, 3) uint8."""
    from PIL import Image, ImageDraw, ImageFont

    h, w = panels[0].rgb.shape[:2]
    n = len(panels)
    canvas = Image.new("RGB", (n * w + (n - 1) * GAP, HEADER + h), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default(size=12)
    for i, p in enumerate(panels):
        x = i * (w + GAP)
        canvas.paste(Image.fromarray(p.rgb), (x, HEADER))
        caption = f"{title}  {p.caption}" if title and i == 0 else p.caption
        draw.text((x + 2, 2), caption, fill=(0, 0, 0), font=font)
    return np.asarray(canvas)


def write_png(rgb: np.ndarray, path: Path) -> Path:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path, optimize=True)
    return path


class StoreFrames:
    """Reads the arrays the panels need, for chosen global frames, through the loader's pinned,
    current-only view of a published store (stale or disabled stages' leftovers are not shown)."""

    def __init__(self, store: str | Path):
        from pipeline.consumers.loader import FeatureStore
        from pipeline.core.errors import ConfigError

        self.fs = FeatureStore(store)
        self.path = self.fs.path
        self.present = set(self.fs.present_arrays())
        if "frames/image" not in self.present:
            why = self.fs.store.dropped_note("frames/image") or "run `soft features` first"
            raise ConfigError(f"store {self.path} has no frames/image: {why}")
        self.n_frames = self.fs.n_frames
        self.attrs = self.fs.attrs

    def has(self, name: str) -> bool:
        """Present, and written by a stage the last run left current."""
        return name in self.present

    def check_frames(self, frames: list[int]) -> None:
        from pipeline.core.errors import ConfigError

        bad = [f for f in frames if not 0 <= f < self.n_frames]
        if bad:
            raise ConfigError(f"frames {bad} outside store {self.path} (0..{self.n_frames - 1})")

    def read(self, frames: list[int]) -> dict[str, np.ndarray]:
        """name -> array with one row per frame in `frames` (names the store lacks are left out)."""
        self.check_frames(frames)
        rows = np.asarray(frames, dtype=np.int64)
        names = ["frames/image", "frames/episode_index", "frames/frame_index"]
        names += [n for n, _ in LABEL_PANELS]
        return {n: self.fs.rows(n, rows) for n in names if self.has(n)}

    def episodes(self) -> list[tuple[int, int, int, str]]:
        """(episode id, first frame, one past the last, task) per episode."""
        fs = self.fs
        return [
            (int(e), int(a), int(b), str(t))
            for e, a, b, t in zip(fs.episode_ids, fs.episode_from, fs.episode_to, fs.tasks)
        ]


def render_frames(store: StoreFrames, frames: list[int], out_dir: Path) -> list[Path]:
    """One PNG per frame, `frame_<global index>.png` under out_dir."""
    arrays = store.read(frames)
    paths = []
    for i, f in enumerate(frames):
        row = {name: a[i] for name, a in arrays.items()}
        title = f"f{f}"
        if "frames/episode_index" in row:
            title = f"ep {int(row['frames/episode_index'])} t{int(row['frames/frame_index'])}"
        rgb = compose(frame_panels(row), title)
        paths.append(write_png(rgb, out_dir / f"frame_{f:06d}.png"))
    return paths


def pick_frames(start: int, stop: int, k: int) -> list[int]:
    """k frames spread evenly over [start, stop), first and last included."""
    if stop <= start or k <= 0:
        return []
    return sorted({round(float(x)) for x in np.linspace(start, stop - 1, k)})


def default_report_dir(store: str | Path) -> Path:
    """`<store>.report` beside a local store; `<prefix's last part>.report` in the current directory
    for one on object storage (s3://bucket/stores/mw_hammer -> mw_hammer.report)."""
    from pipeline.store import beside_store, location_name

    return beside_store(store, location_name(store) + ".report")


def write_report(store: str | Path, out_dir: str | Path | None = None, frames_per_episode: int = 3) -> Path:
    """Contact sheet: `frames_per_episode` frames of every episode as PNGs plus index.html; returns the
    html path. Default out_dir: `default_report_dir(store)`; PNGs of an earlier report there are replaced.
    `store`: a directory or an Icechunk store (its main's tip when opened)."""
    from pipeline.store import location_name

    sf = StoreFrames(store)
    out = Path(out_dir) if out_dir else default_report_dir(store)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("frame_*.png"):
        old.unlink()
    episodes = sf.episodes()
    chosen = [(ep, pick_frames(lo, hi, frames_per_episode), task) for ep, lo, hi, task in episodes]
    render_frames(sf, [f for _, fs, _ in chosen for f in fs], out)
    panels = ["frame"] + [c for n, c in LABEL_PANELS if sf.has(n)]
    meta = ", ".join(f"{k} {sf.attrs[k]}" for k in ("dataset", "backbone") if sf.attrs.get(k))
    if sf.fs.snapshot_id:
        meta += f", snapshot {sf.fs.snapshot_id}"
    name = location_name(sf.path)
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>soft report: {html.escape(name)}</title>",
        "<style>body{font-family:sans-serif} img{max-width:100%} h2{margin-bottom:2px}</style></head><body>",
        f"<h1>{html.escape(name)}</h1>",
        f"<p>{html.escape(meta)}; {sf.n_frames} frames, {len(episodes)} episodes; "
        f"written {time.strftime('%Y-%m-%d %H:%M:%S')}.</p>",
        f"<p>Panels: {html.escape(', '.join(panels))}. Counts in brackets: objects (labels other than 0).</p>",
    ]
    for ep, frames, task in chosen:
        head = f"episode {ep}" + (f": {task}" if task else "")
        parts.append(f"<h2>{html.escape(head)}</h2>")
        for f in frames:
            name = f"frame_{f:06d}.png"
            parts.append(f"<p>frame {f}<br><a href='{name}'><img src='{name}' alt='frame {f}'></a></p>")
    parts.append("</body></html>")
    index = out / "index.html"
    index.write_text("\n".join(parts))
    return index


def parse_frames(text: str) -> list[int]:
    """'0,10,20' or '0-5,9' -> sorted unique frame indices."""
    from pipeline.core.errors import ConfigError

    frames: set[int] = set()
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            lo, sep, hi = part.partition("-")
            frames.update(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    except ValueError:
        raise ConfigError(
            f"--frames {text!r}: expected comma-separated frames or ranges, e.g. 0,10,20-22"
        ) from None
    if not frames:
        raise ConfigError("--frames: no frames given")
    return sorted(frames)


def _show_masks(args: argparse.Namespace) -> int:
    from pipeline.store import beside_store, location_name

    sf = StoreFrames(args.store)
    stem = Path(location_name(args.store)).stem
    out = Path(args.out) if args.out else beside_store(args.store, f"{stem}_masks")
    for p in render_frames(sf, parse_frames(args.frames), out):
        print(p)
    return 0


def _show_report(args: argparse.Namespace) -> int:
    print(write_report(args.store, args.out or None, args.frames_per_episode))
    return 0


def add_parser(show_subparsers) -> None:
    """Register `soft show masks` and `soft show report` under the `show` command's sub-parsers."""
    p = show_subparsers.add_parser(
        "masks", help="PNG per frame: image, SOFT patch labels, CRF masks, odin, maskcut, ground truth"
    )
    p.add_argument(
        "--store", required=True, help="feature store: a .zarr directory, PATH.icechunk, s3:// or gs://"
    )
    p.add_argument("--frames", required=True, help="global frames: '0,10,20' or ranges '0-5'")
    p.add_argument(
        "--out",
        default="",
        help="output folder (default: <store stem>_masks beside the store; here for s3://, gs://)",
    )
    p.set_defaults(func=_show_masks)
    r = show_subparsers.add_parser("report", help="contact sheet: a few frames per episode and index.html")
    r.add_argument(
        "--store", required=True, help="feature store: a .zarr directory, PATH.icechunk, s3:// or gs://"
    )
    r.add_argument("--frames-per-episode", type=int, default=3)
    r.add_argument(
        "--out",
        default="",
        help="output folder (default: <store>.report/ beside the store; here for s3://, gs://)",
    )
    r.set_defaults(func=_show_report)
