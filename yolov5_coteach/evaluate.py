"""Evaluation that honours ignore regions (KITTI DontCare, BDD100K ignored classes and crowds, COCO ``iscrowd``).

The converters write ignore regions to a sidecar next to the labels (``<root>/ignore/<split>/<stem>.txt``, one
normalised ``cx cy w h`` per line). As the official KITTI and BDD100K evaluations do, a detection that matches no
ground-truth box (IoU < 0.5) but lies mostly inside an ignore region (intersection over its own area within the
image ≥ 0.5) is
neither a true nor a false positive: it is removed before Ultralytics' metrics see it. Everything else is Ultralytics'
``DetectionValidator``, so the two numbers are comparable side by side::

    python -m yolov5_coteach.evaluate --weights runs/coteach/exp/weights/best.pt --data kitti.yaml
"""

from __future__ import annotations

import argparse

import torch

from .compat import DetectionValidator
from .ignore_regions import ignore_path_of, read_ignore_regions  # noqa: F401 (re-exported)


def kept_predictions(pred: torch.Tensor, gt: torch.Tensor, ignore: torch.Tensor, ioa: float = 0.5,
                     iou: float = 0.5) -> torch.Tensor:
    """Bool mask of the predictions to evaluate: all but those matching no ground truth that lie inside an ignore region.

    Args:
        pred (torch.Tensor): (N, 4) xyxy predictions.
        gt (torch.Tensor): (M, 4) xyxy ground truth.
        ignore (torch.Tensor): (K, 4) xyxy ignore regions.
        ioa (float): Share of a prediction's own area inside one region that makes it ignored.
        iou (float): IoU with a ground-truth box that makes a prediction a candidate match (never ignored).

    Examples:
        >>> p = torch.tensor([[0.0, 0.0, 10.0, 10.0], [50.0, 50.0, 60.0, 60.0]])
        >>> kept_predictions(p, torch.zeros(0, 4), torch.tensor([[45.0, 45.0, 100.0, 100.0]]))
        tensor([ True, False])
    """
    import torchvision

    keep = torch.ones(len(pred), dtype=torch.bool, device=pred.device)
    if not len(pred) or not len(ignore):
        return keep
    lt = torch.max(pred[:, None, :2], ignore[None, :, :2])
    rb = torch.min(pred[:, None, 2:], ignore[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)  # (N, K)
    area = (pred[:, 2:] - pred[:, :2]).clamp(min=0).prod(-1).clamp(min=1e-9)
    inside = (inter / area[:, None]).max(1).values >= ioa
    matched = torchvision.ops.box_iou(pred, gt).max(1).values >= iou if len(gt) else torch.zeros_like(keep)
    return keep & ~(inside & ~matched)


class IgnoreRegionValidator(DetectionValidator):
    """``DetectionValidator`` that drops detections inside ignore regions (see the module docstring).

    Attributes:
        ignored (int): Detections removed so far.
    """

    def init_metrics(self, model):
        """Upstream set-up; the count of ignored detections starts at 0."""
        super().init_metrics(model)
        self.ignored = 0

    def update_metrics(self, preds: list[dict[str, torch.Tensor]], batch: dict) -> None:
        """Remove ignored detections from each image's predictions, then Ultralytics' update."""
        for si, pred in enumerate(preds):
            regions = read_ignore_regions(ignore_path_of(batch["im_file"][si]))
            if not len(regions) or not len(pred["cls"]):
                continue
            pb = self._prepare_batch(si, batch)
            (h0, w0), ((gy, gx), (px, py)) = pb["ori_shape"], pb["ratio_pad"]  # original size; gain and pad
            cx, cy, w, h = regions.to(pred["bboxes"].device).unbind(-1)
            xyxy = torch.stack([(cx - w / 2) * w0, (cy - h / 2) * h0, (cx + w / 2) * w0, (cy + h / 2) * h0], -1)
            xyxy = xyxy * torch.tensor([gx, gy, gx, gy], device=xyxy.device) + torch.tensor(
                [px, py, px, py], device=xyxy.device)  # the letterboxed input's pixels, like pred and gt boxes
            ih, iw = pb["imgsz"]
            inside_image = pred["bboxes"].clone()  # the part of a box beyond the image is in no region either way
            inside_image[:, [0, 2]] = inside_image[:, [0, 2]].clamp(0, iw)
            inside_image[:, [1, 3]] = inside_image[:, [1, 3]].clamp(0, ih)
            keep = kept_predictions(inside_image, pb["bboxes"], xyxy)
            self.ignored += int((~keep).sum())
            preds[si] = {k: (v[keep] if isinstance(v, torch.Tensor) and len(v) == len(keep) else v)
                         for k, v in pred.items()}
        super().update_metrics(preds, batch)


def evaluate(weights: str, data: str, imgsz: int = 640, batch: int = 16, device: str = "cpu", **kw) -> dict:
    """Ultralytics' mAP and the ignore-region mAP of one checkpoint on ``data``'s val split, side by side."""
    from ultralytics import YOLO

    from .resources import resolve_config

    data = resolve_config(data, "data")  # the same resolution as --data: a path, one of ours, or Ultralytics'
    model = YOLO(weights)
    args = dict(data=data, imgsz=imgsz, batch=batch, device=device, plots=False, verbose=False, **kw)
    plain = model.val(**args)
    v = IgnoreRegionValidator(args={**args, "model": weights, "mode": "val"})
    ign = v(model=model.model)
    return {"mAP50": float(plain.box.map50), "mAP50-95": float(plain.box.map),
            "mAP50 (ignore regions)": float(ign["metrics/mAP50(B)"]),
            "mAP50-95 (ignore regions)": float(ign["metrics/mAP50-95(B)"]), "ignored detections": v.ignored}


def main(argv=None) -> dict:
    """CLI: both mAPs of a checkpoint."""
    p = argparse.ArgumentParser(description="mAP with and without ignore regions (KITTI DontCare, BDD crowds, ...)")
    p.add_argument("--weights", required=True)
    p.add_argument("--data", required=True, help="data yaml (path or built-in name)")
    p.add_argument("--imgsz", type=int, default=640)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)
    out = evaluate(a.weights, a.data, a.imgsz, a.batch, a.device)
    for k, v in out.items():
        print(f"{k}: {v:.4f}" if isinstance(v, float) else f"{k}: {v}")
    return out


if __name__ == "__main__":
    from .console import run

    run(main)
