"""Backbone registry and loading: entries agree with timm, local files load, bad input is named."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from pipeline.models.backbones import (
    BACKBONES,
    BackboneError,
    backbone_info,
    create_model,
    load_backbone,
    read_state_dict,
)

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


@pytest.mark.parametrize("name", list(BACKBONES))
def test_entry_matches_timm_architecture(name: str) -> None:
    info = BACKBONES[name]
    with torch.device("meta"):  # shapes only, no weights allocated
        m = create_model(info)
    if info.has_attention:
        assert tuple(m.patch_embed.patch_size) == (info.patch_size, info.patch_size)
        assert m.num_prefix_tokens == info.num_prefix_tokens
        assert getattr(m, "num_reg_tokens", 0) == info.num_registers
    else:
        assert not hasattr(m, "blocks")
        assert m.feature_info[-1]["reduction"] == info.patch_size


def test_unknown_name_lists_the_names() -> None:
    with pytest.raises(BackboneError, match="unknown backbone 'vit_huge'.*dinov2_vits14.*convnext_t"):
        backbone_info("vit_huge")


@pytest.fixture(scope="module")
def dino_s16_state() -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    sd = create_model(backbone_info("dino_vits16"), init=False).state_dict()
    for key in ("cls_token", "reg_token", "pos_embed"):  # left empty by init=False
        if key in sd:
            sd[key] = torch.randn_like(sd[key]) * 0.02
    return sd


@pytest.mark.parametrize("suffix", [".safetensors", ".pth"])
def test_local_weights_round_trip(tmp_path, dino_s16_state, suffix: str) -> None:
    path = tmp_path / f"w{suffix}"
    if suffix == ".safetensors":
        save_file(dino_s16_state, str(path))
    else:
        torch.save({"model": dino_s16_state}, path)  # training-checkpoint wrapper
    model, info = load_backbone("dino_vits16", weights=path)
    assert info.patch_size == 16
    got = model.state_dict()
    for k, v in dino_s16_state.items():
        assert torch.equal(got[k], v), k


def test_local_weights_at_another_input_size_resample_positions(tmp_path, dino_s16_state) -> None:
    path = tmp_path / "w.safetensors"
    save_file(dino_s16_state, str(path))
    model, _ = load_backbone("dino_vits16", weights=path, input_size=320)
    assert model.pos_embed.shape == (1, 1 + 20 * 20, 384)
    with torch.inference_mode():
        assert model.forward_features(torch.zeros(1, 3, 320, 320)).shape == (1, 401, 384)


def test_key_mismatch_lists_missing_and_unexpected(tmp_path, dino_s16_state) -> None:
    sd = dict(dino_s16_state)
    del sd["blocks.3.attn.qkv.weight"]
    sd["blocks.3.attn.qkv_typo.weight"] = torch.zeros(1)
    path = tmp_path / "bad.safetensors"
    save_file(sd, str(path))
    with pytest.raises(BackboneError) as err:
        load_backbone("dino_vits16", weights=path)
    msg = str(err.value)
    assert "bad.safetensors" in msg
    assert "missing keys (1): blocks.3.attn.qkv.weight" in msg
    assert "unexpected keys (1): blocks.3.attn.qkv_typo.weight" in msg


def test_weights_for_another_architecture_are_refused(tmp_path, dino_s16_state) -> None:
    path = tmp_path / "s16.safetensors"
    save_file(dino_s16_state, str(path))
    with pytest.raises(BackboneError, match="vit_base_patch16_224"):
        load_backbone("dino_vitb16", weights=path)


def test_pickled_objects_are_not_loaded(tmp_path) -> None:
    path = tmp_path / "evil.pth"
    torch.save({"state": torch.nn.Linear(2, 2)}, path)  # a module, not tensors
    with pytest.raises(BackboneError, match="cannot read backbone weights"):
        read_state_dict(path)


def test_missing_file_is_named(tmp_path) -> None:
    with pytest.raises(BackboneError, match="nope.pth does not exist"):
        load_backbone("dino_vits16", weights=tmp_path / "nope.pth")


def test_hub_backbone_offline_names_the_local_file_route() -> None:
    # conftest sets HF_HUB_OFFLINE=1: timm's pretrained download must fail fast, and say what to do.
    with pytest.raises(BackboneError, match=r"backbone\.weights=PATH"):
        load_backbone("dino_vits16")
