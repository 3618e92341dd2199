"""Which boxes would box correction's agree gate move, and would they end up closer to the truth? Offline probe.

For every train box of a demo-generated dataset, each model of a pair (the final EMA models, or with ``--epoch N``
the snapshot of that epoch, i.e. the judges ``--correct-gate agree-frozen`` takes at T_k) gives its best detection of
the labelled class. Where both overlap the label (IoU ≥ 0.5, as in training) the gate's gap is measured with the
training code (``correction.agreement_weights``), and for a grid of (floor, margin) this prints the share of boxes
moved and the mean change of their IoU with the clean box, for the boxes drawn right (tags ``clean`` and ``wrong``:
the class may be wrong, the extent is not) and the loose ones apart (the injector's record, ``noise.json``, and the
clean twin). Unlike training it reads the clean labels: it is a probe of the gate,
never an input to it.

    python benchmarks/correction_gate.py RUN_DIR DATASET_ROOT [--epoch N] [--clean CLEAN_LABELS_DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).parent))
from why_dropped import read_boxes  # noqa: E402

GRID = ((0.0, 0.2), (0.05, 0.1), (0.1, 0.1), (0.1, 0.2), (0.15, 0.1))  # (floor, margin); (0, 0.2) = agree's default


def xyxy(b) -> torch.Tensor:
    """Normalised ``cx cy w h`` (a label line's box) as an (n, 4) xyxy tensor."""
    from yolov5_coteach.compat import xywh2xyxy

    return xywh2xyxy(torch.tensor(b, dtype=torch.float32).reshape(-1, 4))


def load_pair(run: Path, epoch: int | None, tmp: Path):
    """Both models of a run as ``YOLO`` objects: ``last.pt``/``last_g.pt``, or f and g of ``epoch{N}.pt``."""
    from ultralytics import YOLO

    if epoch is None:
        return YOLO(run / "weights" / "last.pt"), YOLO(run / "weights" / "last_g.pt")
    ck = torch.load(run / "weights" / f"epoch{epoch}.pt", weights_only=False)
    g = tmp / f"epoch{epoch}_g.pt"
    torch.save({"ema": ck["ema_g"], "model": None, "train_args": ck["train_args"]}, g)
    return YOLO(run / "weights" / f"epoch{epoch}.pt"), YOLO(g)


def matched_boxes(run: Path, root: Path, clean_dir: Path, epoch: int | None, imgsz: int) -> pd.DataFrame:
    """One row per train box both models detect with its labelled class at IoU ≥ 0.5: label, twin, both boxes."""
    from yolov5_coteach.compat import bbox_iou

    log = json.loads((root / "noise.json").read_text())["images"]
    images = sorted((root / "images" / "train").glob("*.jpg"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        mf, mg = load_pair(run, epoch, Path(tmp))
        for i in range(0, len(images), 32):
            chunk = images[i:i + 32]
            dets = [m.predict(chunk, imgsz=imgsz, conf=0.001, iou=0.6, verbose=False) for m in (mf, mg)]
            for k, p in enumerate(chunk):
                rec = log.get(p.stem)
                labels = read_boxes(root / "labels" / "train" / f"{p.stem}.txt")
                if rec is None or not labels:
                    continue
                missed = [tuple(m) for m in rec["missed"]]
                twins = [c for c in read_boxes(clean_dir / f"{p.stem}.txt")
                         if not any(np.allclose(c, m) for m in missed)]
                for j, lab in enumerate(labels):
                    tag = rec["tags"][j] if j < len(rec["tags"]) else "?"
                    if tag in ("halluc", "background") or j >= len(twins):
                        continue  # no clean twin to measure against
                    t = xyxy(lab[1:])
                    best = []
                    for r in (dets[0][k], dets[1][k]):
                        same = r.boxes.cls.cpu() == lab[0]
                        if not same.any():
                            break
                        bx = r.boxes.xyxyn.cpu()[same]
                        iou = bbox_iou(t, bx, xywh=False).view(-1)
                        if float(iou.max()) < 0.5:
                            break
                        best.append(bx[int(iou.argmax())])
                    if len(best) == 2:
                        rows.append({"tag": tag, "label": t[0], "twin": xyxy(twins[j][1:])[0],
                                     "f": best[0], "g": best[1]})
    return pd.DataFrame(rows)


def gate_table(t: pd.DataFrame) -> pd.DataFrame:
    """Per (floor, margin): share moved and mean ΔIoU with the clean box, all / right / loose boxes."""
    from yolov5_coteach.compat import bbox_iou
    from yolov5_coteach.correction import agreement_weights, blend

    stack = lambda k: torch.stack(list(t[k]))  # noqa: E731
    label, twin, f, g = stack("label"), stack("twin"), stack("f"), stack("g")
    clean = torch.tensor(~t.tag.str.contains("loose").to_numpy())  # the box itself is right
    before = bbox_iou(label, twin, xywh=False).view(-1)
    out = []
    for floor, margin in GRID:
        w, moved = agreement_weights(label, f, g, 1.0, margin, floor=floor)
        after = bbox_iou(blend(label, (f + g) / 2, w), twin, xywh=False).view(-1)
        d = after - before
        out.append({"floor": floor, "margin": margin, "moved": float(moved.float().mean()),
                    "moved_right": float(moved[clean].float().mean()) if clean.any() else float("nan"),
                    "moved_loose": float(moved[~clean].float().mean()) if (~clean).any() else float("nan"),
                    "dIoU_all": float(d.mean()), "dIoU_right": float(d[clean].mean()) if clean.any() else float("nan"),
                    "dIoU_loose": float(d[~clean].mean()) if (~clean).any() else float("nan")})
    return pd.DataFrame(out)


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("run", type=Path)
    p.add_argument("root", type=Path, help="dataset root: images/train, labels/train, noise.json")
    p.add_argument("--epoch", type=int, default=None, help="use the snapshot epoch{N}.pt (needs --set save_period)")
    p.add_argument("--clean", type=Path, default=None, help="clean twin labels (default ROOT/clean/labels/train)")
    p.add_argument("--imgsz", type=int, default=128)
    a = p.parse_args()
    t = matched_boxes(a.run, a.root, a.clean or a.root / "clean" / "labels" / "train", a.epoch, a.imgsz)
    print(f"{a.run.name}{'' if a.epoch is None else f' epoch {a.epoch}'}: {len(t)} boxes matched by both models "
          f"({int(t.tag.str.contains('loose').sum())} loose)")
    print(gate_table(t).round(4).to_string(index=False))
