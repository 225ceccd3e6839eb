"""`soft show attention --store S --frame I`: a PNG to eyeball what the attend stage stored.

Panels: the frame; the rollout row of one patch (what that patch's final token
draws on); a PCA of the patch features as RGB; the last layer's CLS attention,
one panel per head. Rendering works on plain arrays (`render_attention_png`), so
it serves any caller, not only the CLI.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _upsample(grid: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour upsampling of a (gh,gw[,C]) grid to an image size (H,W)."""
    gh, gw = grid.shape[:2]
    rows = np.minimum(np.arange(size[0]) * gh // size[0], gh - 1)
    cols = np.minimum(np.arange(size[1]) * gw // size[1], gw - 1)
    return grid[rows][:, cols]


def pca_rgb(feats: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """(N,D) features -> (gh,gw,3) in [0,1]: the first three principal components, each min-max scaled."""
    from sklearn.decomposition import PCA

    x = feats.astype(np.float32)
    k = min(3, *x.shape)
    comps = PCA(n_components=k, random_state=0).fit_transform(x)
    comps = (comps - comps.min(0)) / np.maximum(comps.max(0) - comps.min(0), 1e-12)
    if k < 3:
        comps = np.concatenate([comps, np.zeros((len(x), 3 - k), np.float32)], 1)
    return comps.reshape(*grid, 3)


def render_attention_png(
    image: np.ndarray,
    cls_attn: np.ndarray | None,
    rollout: np.ndarray | None,
    feats: np.ndarray,
    grid_shape: tuple[int, int] | np.ndarray,
    patch: int | None,
    out_path: str | Path,
    artifact: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Write the PNG. image (H,W,3) u8; cls_attn (h,N); rollout (N,N); feats (N,D); patch: the
    rollout row to show (None: the patch with the most CLS attention, else the grid centre).
    cls_attn/rollout may be None (backbones without attention)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gh, gw = (int(v) for v in np.asarray(grid_shape).reshape(-1)[:2])
    n = gh * gw
    if feats.shape[0] != n:
        raise ValueError(f"feats has {feats.shape[0]} patches, grid {gh}x{gw} has {n}")
    if patch is None:
        patch = (
            int(cls_attn.astype(np.float32).mean(0).argmax())
            if cls_attn is not None
            else (gh // 2) * gw + gw // 2
        )
    if not 0 <= patch < n:
        raise ValueError(f"patch {patch} outside the {gh}x{gw} grid (0..{n - 1})")
    size = image.shape[:2]
    heads = 0 if cls_attn is None else cls_attn.shape[0]
    cols = max(3, heads)
    fig, axes = plt.subplots(2, cols, figsize=(2.6 * cols, 5.6), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    pr, pc = divmod(patch, gw)
    cy, cx = (pr + 0.5) * size[0] / gh, (pc + 0.5) * size[1] / gw

    axes[0, 0].imshow(image)
    axes[0, 0].set_title("frame")
    if artifact is not None and artifact.any():
        ys, xs = np.nonzero(artifact.reshape(gh, gw))
        axes[0, 0].scatter((xs + 0.5) * size[1] / gw, (ys + 0.5) * size[0] / gh, marker="x", c="yellow", s=14)
        axes[0, 0].set_title(f"frame ({int(artifact.sum())} artifacts x)")
    ax = axes[0, 1]
    if rollout is not None:
        row = rollout[patch].astype(np.float32).reshape(gh, gw)
        row[pr, pc] = np.nan  # its own skip connection dwarfs the rest
        ax.imshow(image)
        ax.imshow(_upsample(row, size), alpha=0.65, cmap="inferno")
        ax.scatter([cx], [cy], marker="+", c="cyan", s=80)
        ax.set_title(f"rollout row of patch ({pr},{pc})")
    else:
        ax.text(0.5, 0.5, "no rollout stored", ha="center", va="center", transform=ax.transAxes)
    axes[0, 2].imshow(_upsample(pca_rgb(feats, (gh, gw)), size))
    axes[0, 2].set_title("PCA of patch features")
    for h in range(heads):
        axes[1, h].imshow(_upsample(cls_attn[h].astype(np.float32).reshape(gh, gw), size), cmap="viridis")
        axes[1, h].set_title(f"CLS attention, head {h}")
    if heads == 0:
        axes[1, 0].text(0.5, 0.5, "no attention (CNN backbone)", ha="center", va="center")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def read_frame(store: str | Path, frame: int) -> dict[str, np.ndarray | None]:
    """The arrays of one frame from a feature store (attention arrays None when absent), through
    the loader's pinned view."""
    from pipeline.consumers.loader import FeatureStore, LoaderError

    try:
        fs = FeatureStore(store)
    except LoaderError as e:
        raise FileNotFoundError(str(e)) from None
    present = set(fs.present_arrays())
    if not 0 <= frame < fs.n_frames:
        raise IndexError(f"frame {frame} outside store {fs.path} (0..{fs.n_frames - 1})")

    def get(name: str, required: bool = True) -> np.ndarray | None:
        if name not in present:
            if required:
                try:
                    fs.array_name(name)  # its LoaderError says why: dropped, stale, disabled, never made
                except LoaderError as e:
                    raise KeyError(str(e)) from None
            return None
        return fs.rows(name, np.array([frame]))[0]

    return {
        "image": get("frames/image"),
        "feats": get("attend/feats"),
        "grid_shape": get("attend/grid_shape"),
        "cls_attn": get("attend/cls_attn", False),
        "rollout": get("attend/rollout", False),
        "artifact": get("attend/artifact", False),
    }


def _show_attention(args: argparse.Namespace) -> int:
    from pipeline.core.errors import ConfigError

    try:
        a = read_frame(args.store, args.frame)
    except (FileNotFoundError, KeyError, IndexError) as e:
        raise ConfigError(str(e).strip("'\"")) from None
    gh, gw = (int(v) for v in a["grid_shape"])
    patch = None
    if args.patch:
        r, _, c = args.patch.partition(",")
        patch = int(r) * gw + int(c) if c else int(r)
    from pipeline.store import beside_store, location_name

    name = location_name(args.store)
    default = beside_store(args.store, f"{Path(name).stem}_attention_f{args.frame}.png")
    out = Path(args.out) if args.out else default
    render_attention_png(
        a["image"],
        a["cls_attn"],
        a["rollout"],
        a["feats"],
        (gh, gw),
        patch,
        out,
        a["artifact"],
        title=f"{name} frame {args.frame}",
    )
    print(out)
    return 0


def add_parser(subparsers) -> None:
    """Register `soft show attention`. Other `soft show X` modules can reuse the `show` parser:
    its sub-command action is kept as `show_parser.soft_subcommands`."""
    show = subparsers.choices.get("show") or subparsers.add_parser("show", help="render pictures of a store")
    sub = getattr(show, "soft_subcommands", None)
    if sub is None:
        sub = show.add_subparsers(dest="show_what", required=True)
        show.soft_subcommands = sub
    p = sub.add_parser("attention", help="PNG: frame, CLS attention per head, a rollout row, PCA of features")
    p.add_argument(
        "--store", required=True, help="feature store: a .zarr directory, PATH.icechunk, s3:// or gs://"
    )
    p.add_argument("--frame", type=int, required=True, help="global frame index")
    p.add_argument(
        "--patch", default="", help="rollout row: 'ROW,COL' or a flat index (default: max CLS attention)"
    )
    p.add_argument("--out", default="", help="PNG path (default: beside the store; here for s3://, gs://)")
    p.set_defaults(func=_show_attention)
