"""The torch permutohedral mean field against pydensecrf, which implements the same algorithm in C++."""

import numpy as np
import pydensecrf.densecrf as dcrf
import pytest
import torch
from pydensecrf.utils import unary_from_softmax

from stages.permutohedral import Kernel, build_lattice, lattice_filter, mean_field, pixel_features

H, W = 48, 40  # not square: x and y must not be swapped


def _image(seed: int) -> np.ndarray:
    """Two colour blobs with noise: edges that do not follow any grid."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:H, :W]
    img = np.full((H, W, 3), (50, 60, 70), np.float64)
    img[(yy - 20) ** 2 + (xx - 15) ** 2 < 12**2] = (210, 40, 40)
    img[(yy > 30) & (xx > 22)] = (40, 190, 60)
    return np.clip(img + rng.normal(0, 10, img.shape), 0, 255).astype(np.uint8)


def _probs(seed: int, n_labels: int) -> np.ndarray:
    rng = np.random.default_rng(seed + 100)
    p = rng.random((n_labels, H, W)).astype(np.float32) ** 3
    return p / p.sum(0, keepdims=True)


def _pydensecrf(image, probs, n_iter, gauss=(3.0, 3.0), bilat=(20.0, 13.0, 10.0)):
    n_labels = probs.shape[0]
    crf = dcrf.DenseCRF2D(W, H, n_labels)
    crf.setUnaryEnergy(np.ascontiguousarray(unary_from_softmax(probs)))
    crf.addPairwiseGaussian(sxy=gauss[0], compat=gauss[1])
    crf.addPairwiseBilateral(sxy=bilat[0], srgb=bilat[1], rgbim=np.ascontiguousarray(image), compat=bilat[2])
    return np.asarray(crf.inference(n_iter)).reshape(n_labels, H * W).T


def _torch(images, probs, n_iter, gauss=(3.0, 3.0), bilat=(20.0, 13.0, 10.0)):
    frames = torch.from_numpy(np.stack(images))
    unary = torch.cat([torch.from_numpy(unary_from_softmax(p).T.copy()) for p in probs])
    kernels = [
        Kernel.build(*pixel_features(frames, gauss[0]), gauss[1]),
        Kernel.build(*pixel_features(frames, bilat[0], bilat[1]), bilat[2]),
    ]
    return mean_field(unary, kernels, n_iter).numpy()


@pytest.mark.parametrize("n_labels,n_iter", [(2, 1), (4, 5), (7, 10)])
def test_mean_field_equals_pydensecrf(n_labels, n_iter):
    image, probs = _image(n_labels), _probs(n_labels, n_labels)
    ours = _torch([image], [probs], n_iter)
    ref = _pydensecrf(image, probs, n_iter)
    assert np.abs(ours - ref).max() < 1e-4
    assert (ours.argmax(1) == ref.argmax(1)).all()


def test_frames_in_one_batch_do_not_interact():
    """The frame id is part of every lattice key: a batch gives each frame its own result."""
    images, probs = [_image(1), _image(2), _image(3)], [_probs(s, 3) for s in (1, 2, 3)]
    batched = _torch(images, probs, 5).reshape(3, H * W, 3)
    for i in range(3):
        alone = _torch([images[i]], [probs[i]], 5)
        assert np.abs(batched[i] - alone).max() < 1e-5
        assert np.abs(batched[i] - _pydensecrf(images[i], probs[i], 5)).max() < 1e-4


def test_lattice_filter_is_a_symmetric_positive_blur():
    """<a, K b> = <K a, b> up to the lattice's approximation (its axis blurs commute only where no
    vertex is missing), K of a constant is positive, and a wider kernel spreads further."""
    frames = torch.from_numpy(_image(0)[None])
    rng = np.random.default_rng(0)
    a, b = (torch.from_numpy(rng.random((H * W, 2), dtype=np.float32)) for _ in range(2))
    lat = build_lattice(*pixel_features(frames, 4.0, 15.0))
    assert torch.allclose((a * lattice_filter(lat, b)).sum(), (lattice_filter(lat, a) * b).sum(), rtol=1e-2)
    assert (lattice_filter(lat, torch.ones(H * W, 1)) > 0).all()
    spike = torch.zeros(H * W, 1)
    spike[20 * W + 20] = 1.0
    narrow = lattice_filter(build_lattice(*pixel_features(frames, 1.0)), spike)
    wide = lattice_filter(build_lattice(*pixel_features(frames, 6.0)), spike)
    assert (wide > 1e-3).sum() > 4 * (narrow > 1e-3).sum()


@pytest.mark.parametrize("value,match", [(1e5, "64-bit"), (1e7, "too large"), (float("nan"), "non-finite")])
def test_features_the_lattice_cannot_hold_are_refused(value, match):
    feats = torch.tensor([[0.0] * 5, [value] * 5])
    with pytest.raises(ValueError, match=match):
        build_lattice(feats, torch.zeros(2, dtype=torch.long))
