"""Ensembles of detectors with a shared anchor grid: exact per-anchor mean, pooled NMS, clear refusals."""

import pytest
import torch
from ultralytics.nn.tasks import DetectionModel

from yolov5_coteach.ensemble import DetectorEnsemble


def make(seed, nc=3):
    torch.manual_seed(seed)
    m = DetectionModel("yolov5n.yaml", nc=nc, verbose=False).eval()
    with torch.no_grad():  # a fresh model's outputs are dominated by its bias init: spread them
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return m


def test_mean_is_the_per_anchor_average_and_nms_pools():
    f, g = make(0), make(1)
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        yf, yg = f(x)[0], g(x)[0]
        mean = DetectorEnsemble([f, g], "mean")(x)[0]
        pooled = DetectorEnsemble([f, g], "nms")(x)[0]
    assert yf.shape == (2, 4 + 3, 84)  # 8x8 + 4x4 + 2x2 anchors at 64 px
    assert not torch.allclose(yf, yg)
    assert torch.allclose(mean, (yf + yg) / 2)
    assert pooled.shape == (2, 7, 168) and torch.equal(pooled[..., :84], yf)


def test_members_must_match():
    with pytest.raises(ValueError, match="same classes"):
        DetectorEnsemble([make(0, nc=3), make(1, nc=2)])
    with pytest.raises(ValueError, match="at least two"):
        DetectorEnsemble([make(0)])
    with pytest.raises(ValueError, match="kind"):
        DetectorEnsemble([make(0), make(1)], "vote")
