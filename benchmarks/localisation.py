"""Where does a model lose mAP50-95: finding the objects or placing the boxes? (issue 12, loose boxes)

For each model: mAP50, mAP75 and mAP50-95 on a val split (Ultralytics' own validator), then every val object's best
detection of its class at ``--conf`` (IoU ≥ 0.5 with it) and, over those matched objects, the mean IoU, the mean
ratio of the detected to the true width and height (geometric mean; > 1: boxes too large), the mean centre offset as
a share of the true width / height, and the correlation between a matched detection's confidence and its IoU (how
well the score ranks the well-placed boxes above the poorly placed ones, which is what mAP at high IoU reads).

    python benchmarks/localisation.py RUN/weights/best.pt [MORE.pt ...] --data data/demo_clean.yaml --imgsz 128
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch


def match_objects(det: torch.Tensor, cls: torch.Tensor, conf: torch.Tensor, gt: torch.Tensor, gt_cls: torch.Tensor,
                  min_iou: float = 0.5) -> dict[str, np.ndarray]:
    """Each object's best detection of its class (IoU ≥ ``min_iou``): per matched object its IoU, log width and height
    ratios (detected / true), centre offsets (share of the true width / height) and the detection's confidence.

    Args:
        det (torch.Tensor): (N, 4) detections, xyxy. cls, conf: (N,) their classes and confidences.
        gt (torch.Tensor): (M, 4) the objects, xyxy, same units. gt_cls: (M,) their classes.
    """
    from torchvision.ops import box_iou

    keys = ("iou", "log_w", "log_h", "dx", "dy", "conf")
    if not len(det) or not len(gt):
        return {k: np.zeros(0) for k in keys}
    iou = box_iou(gt.float(), det.float())  # (M, N)
    iou = iou * (gt_cls.view(-1, 1) == cls.view(1, -1))
    best, j = iou.max(1)
    ok = best >= min_iou
    d, g = det[j[ok]].float(), gt[ok].float()
    gw, gh = g[:, 2] - g[:, 0], g[:, 3] - g[:, 1]
    out = {"iou": best[ok], "log_w": torch.log((d[:, 2] - d[:, 0]) / gw), "log_h": torch.log((d[:, 3] - d[:, 1]) / gh),
           "dx": ((d[:, 0] + d[:, 2]) - (g[:, 0] + g[:, 2])) / 2 / gw,
           "dy": ((d[:, 1] + d[:, 3]) - (g[:, 1] + g[:, 3])) / 2 / gh, "conf": conf[j[ok]].float()}
    return {k: v.detach().cpu().numpy() for k, v in out.items()}


def summarise(m: dict[str, np.ndarray]) -> dict[str, float]:
    """Means over the matched objects (``nan`` for none; the correlation needs two)."""
    n = len(m["iou"])
    corr = float(np.corrcoef(m["conf"], m["iou"])[0, 1]) if n > 1 and m["conf"].std() > 0 else float("nan")
    mean = lambda x: float(np.mean(x)) if n else float("nan")  # noqa: E731
    return {"matched": n, "iou": mean(m["iou"]), "w_ratio": float(np.exp(mean(m["log_w"]))),
            "h_ratio": float(np.exp(mean(m["log_h"]))), "centre": mean(np.hypot(m["dx"], m["dy"])),
            "corr_conf_iou": corr}


def evaluate(weights: str, data: str, imgsz: int, conf: float) -> dict[str, float]:
    """Validator mAPs and the matched-object summary of one model on ``data``'s val split."""
    from ultralytics import YOLO
    from ultralytics.data.utils import IMG_FORMATS, check_det_dataset, img2label_paths

    model = YOLO(weights)
    r = model.val(data=data, imgsz=imgsz, batch=32, device="cpu", plots=False, verbose=False, workers=0)
    val = check_det_dataset(data)["val"]
    images = []
    for v in map(Path, val if isinstance(val, list) else [val]):  # folders or .txt image lists, as Ultralytics reads
        if v.is_dir():
            images += sorted(p for p in v.rglob("*") if p.suffix[1:].lower() in IMG_FORMATS)
        else:
            images += [Path(x.strip()) if Path(x.strip()).is_absolute() else v.parent / x.strip()
                       for x in v.read_text().splitlines() if x.strip()]
    parts = {k: [] for k in ("iou", "log_w", "log_h", "dx", "dy", "conf")}
    for res in model.predict([str(p) for p in images], imgsz=imgsz, conf=conf, device="cpu", verbose=False,
                             stream=True):
        lab = Path(img2label_paths([res.path])[0])
        rows = np.loadtxt(lab, ndmin=2) if lab.exists() and lab.stat().st_size else np.zeros((0, 5))
        h, w = res.orig_shape
        xywh = torch.tensor(rows[:, 1:], dtype=torch.float32) * torch.tensor([w, h, w, h])
        gt = torch.cat([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2], 1)
        m = match_objects(res.boxes.xyxy, res.boxes.cls.long(), res.boxes.conf, gt, torch.tensor(rows[:, 0]).long())
        for k in parts:
            parts[k].append(m[k])
    out = summarise({k: np.concatenate(v) for k, v in parts.items()})
    return {"mAP50": float(r.box.map50), "mAP75": float(r.box.map75), "mAP50-95": float(r.box.map), **out}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("weights", nargs="+")
    p.add_argument("--data", default="data/demo_clean.yaml", help="data yaml whose val split (clean labels) is read")
    p.add_argument("--imgsz", type=int, default=128)
    p.add_argument("--conf", type=float, default=0.25, help="detections below this are not matched")
    args = p.parse_args(argv)
    for w in args.weights:
        s = evaluate(w, args.data, args.imgsz, args.conf)
        name = f"{Path(w).parent.parent.name}/{Path(w).name}"
        print(f"{name}: mAP50 {s['mAP50']:.3f}  mAP75 {s['mAP75']:.3f}  mAP50-95 {s['mAP50-95']:.3f} | "
              f"{s['matched']} objects matched: IoU {s['iou']:.3f}, w x{s['w_ratio']:.3f}, h x{s['h_ratio']:.3f}, "
              f"centre off {s['centre']:.3f}, corr(conf, IoU) {s['corr_conf_iou']:.3f}", flush=True)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    main()
