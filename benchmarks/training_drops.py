"""What does the selection drop *in training*? A finished (or running) pair on augmented train batches (issue 12).

The review queue (``review.csv``) reads the final pair on each train image as it is, without augmentation. Training
ranks boxes in mosaics at the run's image size, where many boxes are small or cut by the crop. This loads a run's
``last.pt`` / ``last_g.pt``, draws a few augmented train batches as the trainer does (Ultralytics' train-mode dataset,
mosaic on), ranks f's boxes on g's selection scores at forget rate ``--rate`` with the run's co-teaching settings,
and prints, for the dropped and for the kept boxes, the quartiles of each model's confidence at its most confident
positive on the box (any class), of that positive's box IoU with the label, of the box side ``sqrt(w·h)`` in pixels,
and the labelled classes. A gate that reads the models on dropped boxes (``--extent-iou``, ``--rebox-conf``) can
only fire on what these numbers allow.

    python benchmarks/training_drops.py benchmarks/out/noisy_demo/defaults_wrong-0.3_e50_i128_s0 --batches 4
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
import yaml


def _load(path: Path):
    from ultralytics.cfg import get_cfg

    from yolov5_coteach.trainer import read_checkpoint

    ck = read_checkpoint(path)  # an error naming the file when it is missing or damaged
    m = (ck.get("ema") or ck["model"]).float()
    m.args = get_cfg()
    for p in m.parameters():
        p.requires_grad_(False)
    return m.train()  # the raw training outputs, as the criterion reads them


def _quartiles(x: torch.Tensor) -> list[float]:
    if not len(x):
        return []
    return [round(float(v), 3) for v in torch.quantile(x.float(), torch.tensor([0.25, 0.5, 0.75]))]


def training_drops(run: Path, rate: float = 0.2, batches: int = 4, batch_size: int = 32, seed: int = 0) -> dict:
    """Quartiles of confidence, IoU with the label and size of the boxes f's selection drops and keeps."""
    from ultralytics.cfg import get_cfg
    from ultralytics.data import build_dataloader, build_yolo_dataset
    from ultralytics.data.utils import check_det_dataset

    from yolov5_coteach.compat import bbox_iou, xywh2xyxy
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.correction import best_positive_boxes, dropped_objects
    from yolov5_coteach.criterion import CoTeachCriterion
    from yolov5_coteach.loss import build_loss_family
    from yolov5_coteach.selection import size_edges

    args = yaml.safe_load((run / "args.yaml").read_text())
    cfg = CoTeachConfig.from_dict(yaml.safe_load((run / "coteach.yaml").read_text()))
    f, g = _load(run / "weights" / "last.pt"), _load(run / "weights" / "last_g.pt")
    crit = CoTeachCriterion(build_loss_family(f), build_loss_family(g), cfg)
    crit.rate = rate
    imgsz = int(args["imgsz"])
    data = check_det_dataset(args["data"])
    hyp = get_cfg(overrides={k: args[k] for k in ("imgsz", "mosaic", "scale", "translate", "fliplr") if k in args})
    ds = build_yolo_dataset(hyp, data["train"], batch_size, data, mode="train", stride=int(f.stride.max()))
    if cfg.size_strata > 1:  # the trainer's edges: the train labels cut into equal-count size strata
        wh = torch.cat([torch.as_tensor(lb["bboxes"]).reshape(-1, 4)[:, 2:4] for lb in ds.labels])
        crit.size_edges = size_edges(wh, cfg.size_strata)
    torch.manual_seed(seed)
    loader = build_dataloader(ds, batch_size, 0, shuffle=True)
    rows = []
    for i, batch in enumerate(loader):
        if i == batches:
            break
        batch["img"] = batch["img"].float() / 255
        lf, lg = crit.loss_f, crit.loss_g
        d_f, d_g = lf.decode(f(batch["img"])), lg.decode(g(batch["img"]))
        a = lf.assign(d_f, batch)
        terms = lg.selection_terms(d_g, a, batch, cfg.select_signal)
        keep, _, _ = crit.keep_masks(terms, a, crit.selection_groups(batch))
        label = xywh2xyxy(batch["bboxes"].float())
        dropped = dropped_objects(keep[a.fg], a.fg_rows, a.n_targets)
        has = torch.zeros(a.n_targets, dtype=torch.bool)
        has[a.fg_rows] = True
        cols = [dropped.float()]
        for fam, d in ((lf, d_f), (lg, d_g)):
            box, conf = best_positive_boxes(fam.peer_boxes(d, a, batch)[0], fam.peer_confidence(d, a), a.fg_rows,
                                            a.n_targets)
            cols += [conf, bbox_iou(box, label, xywh=False).view(-1)]
        wh = batch["bboxes"][:, 2:4].float() * imgsz
        cols += [(wh[:, 0] * wh[:, 1]).sqrt(), batch["cls"].view(-1).float()]
        rows.append(torch.stack(cols, 1)[has])
    t = torch.cat(rows) if rows else torch.zeros(0, 7)
    out = {"rate": rate, "boxes": len(t)}
    nc = len(data["names"])
    for name, m in (("dropped", t[:, 0] > 0), ("kept", t[:, 0] == 0)):
        s = t[m]
        out[name] = {"n": len(s), "conf_f": _quartiles(s[:, 1]), "iou_f": _quartiles(s[:, 2]),
                     "conf_g": _quartiles(s[:, 3]), "iou_g": _quartiles(s[:, 4]), "side_px": _quartiles(s[:, 5]),
                     "classes": torch.bincount(s[:, 6].long(), minlength=nc).tolist()}
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("run", type=Path)
    p.add_argument("--rate", type=float, default=0.2, help="forget rate to rank at (default: r̂ of the demo, 0.2)")
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--batch-size", type=int, default=32)
    a = p.parse_args()
    print(json.dumps(training_drops(a.run, a.rate, a.batches, a.batch_size), indent=1))
