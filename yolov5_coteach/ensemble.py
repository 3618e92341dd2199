"""Ensembles of the two co-trained detectors (or any detectors with the same head and anchor grid).

Two ways to merge two detectors' outputs before Ultralytics' NMS:

- ``mean``: both models share the anchor grid (same architecture and input size), so their per-anchor outputs
  (decoded xywh box and class scores) are averaged anchor by anchor — a per-anchor mean, fused before NMS;
- ``nms``: the predictions of both are pooled and NMS picks among them (Ultralytics' ``Ensemble``).

Either is an ``nn.Module`` that Ultralytics' ``DetectionValidator`` and predictor accept in place of one model.
The shipped checkpoint stays model f alone (``best.pt``): an ensemble costs twice the inference time.

    python -m yolov5_coteach.ensemble --weights runs/x/weights/best.pt runs/x/weights/best_g.pt --data data/demo.yaml
"""

from __future__ import annotations

import argparse

import torch
from torch import nn

from .compat import Ensemble
from .offline import offline_env

KINDS = ("mean", "nms")


class DetectorEnsemble(Ensemble):
    """Several detection models evaluated as one (inference only).

    Args:
        models (list[nn.Module]): Detection models in eval mode with identical heads (same ``nc`` and strides).
        kind (str): ``mean`` (per-anchor average of the raw head outputs) or ``nms`` (pool all boxes).
    """

    def __init__(self, models: list[nn.Module], kind: str = "mean"):
        """Check that the models can be merged and copy the attributes Ultralytics reads from a model."""
        super().__init__()
        self.extend(models)
        if kind not in KINDS:
            raise ValueError(f"ensemble kind must be one of {KINDS}, got {kind!r}")
        if len(models) < 2:
            raise ValueError("an ensemble needs at least two models")
        first = models[0]
        for m in models[1:]:
            if len(m.names) != len(first.names) or not torch.equal(m.stride, first.stride):
                raise ValueError("ensemble members must have the same classes and strides")
        self.kind = kind
        for k in ("stride", "names", "yaml", "args", "task"):
            if hasattr(first, k):
                setattr(self, k, getattr(first, k))

    def forward(self, x, augment=False, profile=False):
        """(B, 4 + nc, A) for ``mean``; ``nms`` is Ultralytics' pooling, (B, 4 + nc, A·n); second output None."""
        if self.kind == "nms":
            return super().forward(x, augment=augment, profile=profile)
        return torch.stack([m(x)[0] for m in self]).mean(0), None

    def fuse(self, verbose: bool = True):
        """Fuse each member's conv+bn (Ultralytics calls this before validation)."""
        for m in self:
            if hasattr(m, "fuse"):
                m.fuse(verbose=verbose)
        return self


def load_ensemble(weights: list[str], kind: str = "mean", device: str = "cpu") -> DetectorEnsemble:
    """Build an ensemble from checkpoint paths (e.g. ``best.pt`` and ``best_g.pt`` of a co-teaching run)."""
    from .compat import load_checkpoint

    return DetectorEnsemble([load_checkpoint(w, device=device)[0].float().eval() for w in weights], kind)


def validate(model, data: str, imgsz: int = 640, batch: int = 32, device: str = "cpu") -> dict[str, float]:
    """Ultralytics validation of one model or an ensemble; returns its metrics dict."""
    from .compat import DetectionValidator

    v = DetectionValidator(args=dict(data=data, imgsz=imgsz, batch=batch, device=device, plots=False, workers=0))
    return dict(v(model=model))


def main(argv=None):
    """CLI: validate the members and their ensemble side by side."""
    p = argparse.ArgumentParser(description="Validate two (or more) detectors and their ensemble.")
    p.add_argument("--weights", nargs="+", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--kind", choices=KINDS, default="mean")
    p.add_argument("--imgsz", type=int, default=640)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--device", default="cpu")
    p.add_argument("--offline", action="store_true", help="no downloads, no network checks")
    a = p.parse_args(argv)
    if a.offline:
        offline_env()
    from .compat import load_checkpoint

    rows = {}
    for w in a.weights:
        rows[w] = validate(load_checkpoint(w, device=a.device)[0].float().eval(), a.data, a.imgsz, a.batch, a.device)
    rows[f"ensemble ({a.kind})"] = validate(load_ensemble(a.weights, a.kind, a.device), a.data, a.imgsz, a.batch,
                                            a.device)
    for name, m in rows.items():
        print(f"{name}: mAP50 {m['metrics/mAP50(B)']:.4f}  mAP50-95 {m['metrics/mAP50-95(B)']:.4f}")
    return rows


if __name__ == "__main__":
    from .console import run

    run(main)
