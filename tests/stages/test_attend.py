"""The attend stage on small frames: random-weight backbones loaded from local files, and the
embedded backbone on a couple of frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import save_file

from pipeline.models.backbones import backbone_info, create_model, load_backbone
from schemas.specs import SPECS
from stages.attend import STAGE, BackboneParams, Params, compute, preprocess, written


def frames(n: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory):
    """Random-weight checkpoints for a few registry architectures (saved like a user's file)."""
    d = tmp_path_factory.mktemp("weights")
    paths: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in paths:
            torch.manual_seed(0)
            # PyTorch's default layer init is random enough and much faster than timm's
            sd = create_model(backbone_info(name), init=False).state_dict()
            for key in ("cls_token", "reg_token", "pos_embed"):  # left empty by init=False
                if key in sd:
                    sd[key] = torch.randn_like(sd[key]) * 0.02
            paths[name] = d / f"{name}.safetensors"
            save_file(sd, str(paths[name]))
        return paths[name]

    return get


def run(params: Params, x: np.ndarray) -> dict[str, np.ndarray]:
    return compute(params, {"frames/image": x}, {})


def test_declared_arrays_are_in_the_schema() -> None:
    for name in STAGE.writes + STAGE.optional_writes:
        assert SPECS[name].stage == "attend"
    assert set(written(Params())) == set(STAGE.writes + STAGE.optional_writes)


def test_writes_every_array_in_its_spec_dtype(weights) -> None:
    p = Params(backbone=BackboneParams(name="dino_vits16", weights=str(weights("dino_vits16"))), batch_size=2)
    x = frames(3, 64, 80)
    out = run(p, x)
    assert set(out) == set(written(p))
    for name, arr in out.items():
        SPECS[name].check(arr)
        assert arr.shape[0] == 3
    n = 4 * 5
    assert out["attend/grid_shape"].tolist() == [[4, 5]] * 3
    assert out["attend/feats"].shape == (3, n, 384)
    assert out["attend/keys"].shape == (3, n, 384)
    assert out["attend/cls_attn"].shape == (3, 6, n)
    assert out["attend/rollout"].shape == (3, n, n)
    np.testing.assert_allclose(out["attend/rollout"].astype(np.float32).sum(-1), 1, atol=1e-2)
    # one batch of three gives the same as batches of two and one
    whole = run(Params(backbone=p.backbone, batch_size=3), x)
    for name in out:
        np.testing.assert_allclose(out[name].astype(np.float32), whole[name].astype(np.float32), atol=2e-3)


IMAGENET_MEAN = np.array([0.485, 0.456, 0.406])  # torchvision's ImageNet statistics, RGB
IMAGENET_STD = np.array([0.229, 0.224, 0.225])


def reference_input(x: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """(F,H,W,3) uint8 -> (F,3,h,w): Pillow's antialiased bilinear resize of each RGB channel in float,
    then ImageNet normalisation written out (a preprocessing independent of the stage's)."""
    h, w = size
    out = []
    for frame in x:
        chans = [
            np.asarray(
                Image.fromarray(frame[..., c].astype(np.float32) / 255, mode="F").resize(
                    (w, h), Image.BILINEAR
                )
            )
            for c in range(3)
        ]
        out.append((np.stack(chans) - IMAGENET_MEAN[:, None, None]) / IMAGENET_STD[:, None, None])
    return torch.from_numpy(np.stack(out).astype(np.float32))


def test_preprocess_is_resize_then_imagenet_normalisation() -> None:
    x = frames(2, 70, 90)  # to 64x96 for 16 px patches: shrinks rows, stretches columns
    info = backbone_info("dino_vits16")
    ours = preprocess(x, info, 0, torch.device("cpu"))
    assert ours.shape == (2, 3, 64, 96)
    ref = reference_input(x, (64, 96))
    np.testing.assert_allclose(ours.numpy(), ref.numpy(), atol=1e-4)
    # no resize at a patch multiple: each pixel only normalised; a mid-grey pixel by hand
    grey = np.full((1, 32, 48, 3), 128, np.uint8)
    want = (128 / 255 - IMAGENET_MEAN) / IMAGENET_STD  # about (0.0741, 0.2052, 0.4265)
    got = preprocess(grey, info, 0, torch.device("cpu"))[0, :, 5, 7].numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_features_follow_layer_and_facet(weights) -> None:
    bp = BackboneParams(name="dino_vits16", weights=str(weights("dino_vits16")))
    x = frames(2, 70, 90)
    last_key = run(Params(backbone=bp, facet="key"), x)
    np.testing.assert_array_equal(last_key["attend/feats"], last_key["attend/keys"])
    token = run(Params(backbone=bp, facet="token"), x)
    model, _ = load_backbone(bp.name, weights=bp.weights)
    with torch.inference_mode():
        ref = model.forward_features(reference_input(x, (64, 96)))[:, 1:]
    np.testing.assert_allclose(token["attend/feats"].astype(np.float32), ref.numpy(), rtol=2e-3, atol=2e-3)
    v0 = run(Params(backbone=bp, facet="value", layer=0), x)["attend/feats"]
    assert v0.shape == (2, 24, 384)
    assert not np.allclose(v0, token["attend/feats"])


def test_register_tokens_are_not_patches(weights) -> None:
    p = Params(backbone=BackboneParams(name="dinov2_vits14_reg", weights=str(weights("dinov2_vits14_reg"))))
    out = run(p, frames(1, 56, 70))
    assert out["attend/grid_shape"].tolist() == [[4, 5]]
    assert out["attend/rollout"].shape == (1, 20, 20)
    assert out["attend/cls_attn"].shape == (1, 6, 20)
    assert out["attend/token_norms"].shape == (1, 20)


def test_convnext_writes_last_stage_features_only(weights) -> None:
    p = Params(backbone=BackboneParams(name="convnext_t", weights=str(weights("convnext_t"))))
    out = run(p, frames(2, 64, 96))
    assert set(out) == set(written(p)) == set(STAGE.writes)
    assert "attend/rollout" not in out and "attend/cls_attn" not in out
    assert out["attend/grid_shape"].tolist() == [[2, 3]] * 2
    assert out["attend/feats"].shape == (2, 6, 768)
    np.testing.assert_array_equal(out["attend/keys"], out["attend/feats"])
    assert out["attend/cls_token"].shape == (2, 768)
    assert not out["attend/artifact"].any()


def test_rollout_can_be_skipped(weights) -> None:
    p = Params(
        backbone=BackboneParams(name="dino_vits16", weights=str(weights("dino_vits16"))), rollout_dtype="none"
    )
    out = run(p, frames(1, 32, 32))
    assert "attend/rollout" not in out
    assert set(out) == set(written(p))


def test_frames_are_resized_to_a_multiple_of_the_patch(weights) -> None:
    bp = BackboneParams(name="dino_vits16", weights=str(weights("dino_vits16")))
    assert run(Params(backbone=bp), frames(1, 70, 90))["attend/grid_shape"].tolist() == [[4, 6]]
    sq = BackboneParams(name=bp.name, weights=bp.weights, input_size=48)
    assert run(Params(backbone=sq), frames(1, 70, 90))["attend/grid_shape"].tolist() == [[3, 3]]


def test_bad_frames_are_refused(weights) -> None:
    p = Params(backbone=BackboneParams(name="dino_vits16", weights=str(weights("dino_vits16"))))
    with pytest.raises(
        ValueError, match=r"frame size 12x40 is smaller than one 16x16 patch of backbone 'dino_vits16'"
    ):
        run(p, frames(1, 12, 40))
    with pytest.raises(ValueError, match="uint8"):
        run(p, frames(1, 32, 32).astype(np.float32))


def test_bad_parameters_are_refused(weights) -> None:
    with pytest.raises(ValueError, match="unknown backbone 'nope'.*dinov2_vits14"):
        BackboneParams(name="nope")
    with pytest.raises(ValueError, match="top_fraction"):
        Params(top_fraction=0)
    with pytest.raises(ValueError, match="layer 12 out of range"):
        bp = BackboneParams(name="dino_vits16", weights=str(weights("dino_vits16")))
        run(Params(backbone=bp, layer=12), frames(1, 32, 32))


def test_artifact_tokens_are_flagged_and_neutralised(weights) -> None:
    bp = BackboneParams(name="dino_vits16", weights=str(weights("dino_vits16")))
    x = frames(2, 64, 64, seed=3)
    # A threshold of 1 x median flags about half the grid: enough to see the effect.
    on = run(Params(backbone=bp, artifact_threshold=1.0), x)
    off = run(Params(backbone=bp, artifacts=False), x)
    flags = on["attend/artifact"]
    assert 0 < flags.sum() < flags.size
    assert not off["attend/artifact"].any()
    norms = on["attend/token_norms"]
    np.testing.assert_array_equal(flags, norms > np.median(norms, axis=1, keepdims=True))
    r = on["attend/rollout"].astype(np.float32)
    f, i = np.argwhere(flags)[0]
    assert r[f, i, i] == pytest.approx(1.0, abs=1e-3)  # only its own skip connection
    assert np.abs(r[f][~flags[f]][:, flags[f]]).max() < 1e-3  # nobody draws on artifacts
    assert not np.allclose(off["attend/rollout"][f, i], r[f, i])
    # flagged keys are replaced by neighbour means, the others are untouched
    ok = ~flags[f]
    np.testing.assert_array_equal(on["attend/keys"][f][ok], off["attend/keys"][f][ok])
    assert not np.allclose(on["attend/keys"][f][~ok], off["attend/keys"][f][~ok])


@pytest.mark.integration
def test_embedded_backbone_on_two_frames(tmp_path) -> None:
    p = Params(backbone=BackboneParams(cache_dir=str(tmp_path)))
    yy, xx = np.mgrid[0:224, 0:224]
    scene = np.stack([xx, yy, np.full_like(xx, 90)], -1).astype(np.uint8)
    scene[60:160, 40:120] = [220, 30, 30]
    out = run(p, np.stack([scene, scene[:, ::-1]]))
    assert out["attend/feats"].shape == (2, 256, 384)
    assert out["attend/cls_attn"].shape == (2, 6, 256)
    for name, arr in out.items():
        SPECS[name].check(arr)
    # the red block holds more CLS attention per patch than the background
    cls = out["attend/cls_attn"][0].astype(np.float32).mean(0).reshape(16, 16)
    inside = np.zeros((16, 16), bool)
    inside[5:11, 3:8] = True
    assert cls[inside].mean() > cls[~inside].mean()


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.reshape(-1, a.shape[-1]).astype(np.float32), b.reshape(-1, b.shape[-1]).astype(np.float32)
    return (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)


@pytest.mark.parametrize("name", ["dino_vits16", "convnext_t"])
def test_bfloat16_forward_stays_close_to_float32(weights, name) -> None:
    bp = BackboneParams(name=name, weights=str(weights(name)))
    x = frames(2, 64, 64, seed=5)
    full = run(Params(backbone=bp), x)
    half = run(Params(backbone=BackboneParams(name=name, weights=bp.weights, precision="bfloat16")), x)
    assert set(half) == set(full)
    for key, arr in half.items():
        SPECS[key].check(arr)  # stored dtypes do not follow the forward's
    assert not np.array_equal(half["attend/feats"], full["attend/feats"])  # it did run in bfloat16
    assert _cosine(half["attend/feats"], full["attend/feats"]).min() > 0.98
    assert _cosine(half["attend/keys"], full["attend/keys"]).min() > 0.98
    if "attend/rollout" in full:
        np.testing.assert_allclose(
            half["attend/rollout"].astype(np.float32), full["attend/rollout"].astype(np.float32), atol=0.02
        )


def test_precision_is_checked_and_fingerprinted() -> None:
    from pipeline.engine.config import fingerprint_params

    with pytest.raises(ValueError, match="precision must be one of float32, bfloat16, got 'float16'"):
        BackboneParams(precision="float16")
    assert fingerprint_params(BackboneParams(precision="bfloat16")) != fingerprint_params(BackboneParams())


def test_bfloat16_on_a_cpu_without_it_warns(weights, monkeypatch) -> None:
    import stages.attend as attend

    monkeypatch.setattr(attend, "cpu_has_bfloat16", lambda: False)
    attend._load.cache_clear()  # a cached load would not warn again
    path = str(weights("dino_vits16"))
    with pytest.warns(UserWarning, match="without native bfloat16.*backbone.precision=float32"):
        attend._load(BackboneParams(name="dino_vits16", weights=path, device="cpu", precision="bfloat16"))
