"""What are a model's false positives on the demo's val split? Distractors, background, duplicates or wrong classes.

The demo draws *distractors* (object-like shapes resembling a class) into every split; the injector labels some of
them in the train split (hallucinations, ``--halluc``), never in val. A model that learned the hallucinated labels
detects val distractors as objects: its precision falls while recall does not. The val split records no distractors,
so this replays the scene generator (``demo.make_scene``) from the dataset's ``demo.json`` spec and checks that the
replayed boxes are the val labels before using the replayed distractors.

Every detection at ``--conf`` is matched greedily by confidence: a true positive (labelled class, IoU ≥ 0.5 with an
unmatched object), else a wrong class (IoU ≥ 0.5 with an object of another class), a distractor (IoU ≥ 0.5 with
one), a duplicate (IoU ≥ 0.5 with an already matched object of its class), poorly localised (IoU ≥ 0.1 with an
object or distractor) or background. Printed per model with precision, recall and the share of val distractors hit.

    python benchmarks/false_positives.py RUN_DIR/weights/best.pt [MORE.pt ...] --root DEMO_ROOT [--conf 0.25]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

KINDS = ("tp", "wrong", "distractor", "duplicate", "loc", "background")


def replay_val(root: Path) -> list[tuple[list, list]]:
    """The val scenes' objects and distractors (normalised ``cls cx cy w h``), checked against the val labels."""
    from yolov5_coteach.demo import make_scene
    from yolov5_coteach.noise import format_yolo_line

    spec = json.loads((root / "demo.json").read_text())["spec"]
    rng = np.random.default_rng(spec["seed"])
    scenes = [make_scene(rng, spec["size"])[1:] for _ in range(spec["n_train"] + spec["n_val"])][spec["n_train"]:]
    for i, (boxes, _) in enumerate(scenes):
        lab = root / "labels" / "val" / f"val_{i:05d}.txt"
        want = "".join(format_yolo_line(*b) + "\n" for b in boxes)
        if lab.read_text() != want:
            raise ValueError(f"{lab}: the replayed scene does not match this label file (generator changed?)")
    return scenes


def _xyxy(boxes: list, size: int) -> torch.Tensor:
    from yolov5_coteach.compat import xywh2xyxy

    t = torch.tensor([b[1:] for b in boxes], dtype=torch.float32).reshape(-1, 4)
    return xywh2xyxy(t) * size


def _iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    import torchvision

    return torchvision.ops.box_iou(a.float(), b.float())  # (len(a), len(b)), empty sides included


def classify(det_xyxy, det_cls, det_conf, boxes: list, distractors: list, size: int) -> dict[str, int]:
    """Count one image's detections by kind (``KINDS``) plus its missed objects (``fn``) and distractors hit."""
    gt, gc = _xyxy(boxes, size), torch.tensor([int(b[0]) for b in boxes])
    ds = _xyxy(distractors, size)
    iou, diou = _iou(det_xyxy, gt), _iou(det_xyxy, ds)
    used = torch.zeros(len(gt), dtype=torch.bool)
    hit = torch.zeros(len(ds), dtype=torch.bool)
    out = dict.fromkeys(KINDS, 0)
    for k in det_conf.argsort(descending=True).tolist():
        same = (gc == det_cls[k]) & (iou[k] >= 0.5)
        if (same & ~used).any():
            used[int(torch.where(same & ~used, iou[k], torch.tensor(-1.0)).argmax())] = True
            out["tp"] += 1
        elif ((gc != det_cls[k]) & (iou[k] >= 0.5)).any():
            out["wrong"] += 1
        elif len(ds) and (diou[k] >= 0.5).any():
            out["distractor"] += 1
            hit |= diou[k] >= 0.5
        elif same.any():
            out["duplicate"] += 1
        elif (iou[k] >= 0.1).any() or (len(ds) and (diou[k] >= 0.1).any()):
            out["loc"] += 1
        else:
            out["background"] += 1
    out.update(fn=int((~used).sum()), objects=len(gt), distractors=len(ds), distractors_hit=int(hit.sum()))
    return out


def analyse(weights: str, root: Path, scenes, conf: float, imgsz: int) -> dict:
    """Totals of ``classify`` over the val split for one model."""
    from ultralytics import YOLO

    model = YOLO(weights)
    ims = [str(root / "images" / "val" / f"val_{i:05d}.jpg") for i in range(len(scenes))]
    tot: dict[str, int] = {}
    for i in range(0, len(ims), 50):
        for j, r in enumerate(model.predict(ims[i:i + 50], imgsz=imgsz, conf=conf, verbose=False)):
            b = r.boxes
            c = classify(b.xyxy.cpu(), b.cls.cpu().long(), b.conf.cpu(), *scenes[i + j], r.orig_shape[0])
            for k, v in c.items():
                tot[k] = tot.get(k, 0) + v
    det = sum(tot[k] for k in KINDS)
    tot["precision"] = round(tot["tp"] / max(det, 1), 4)
    tot["recall"] = round(tot["tp"] / max(tot["objects"], 1), 4)
    tot["distractor_share"] = round(tot["distractors_hit"] / max(tot["distractors"], 1), 4)
    return tot


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("weights", nargs="+")
    p.add_argument("--root", required=True, help="the demo dataset's folder (with demo.json), e.g. "
                   "<Ultralytics datasets_dir>/coteach_demo/demo, or a noise profile's under benchmarks/out/datasets")
    p.add_argument("--conf", type=float, default=0.25)
    p.add_argument("--imgsz", type=int, default=128)
    args = p.parse_args()
    root = Path(args.root)
    scenes = replay_val(root)
    for w in args.weights:
        t = analyse(w, root, scenes, args.conf, args.imgsz)
        print(f"{w}: " + " ".join(f"{k}={v}" for k, v in t.items()), flush=True)


if __name__ == "__main__":
    main()
