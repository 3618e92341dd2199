"""How much cleaner are refined labels? A run's review queue refined rule by rule, scored against the demo's clean twin.

For a demo-generated dataset (clean twin under ``clean/labels/train``), prints for the noisy labels, each refinement
rule alone and the chosen set (:class:`yolov5_coteach.refine.RefineConfig`): matched boxes at IoU 0.5 and 0.75 (same
class; each clean box matched once), the labels that match nothing, split by what they are (another class on a real
object, a real object poorly boxed at IoU 0.1-0.5, or nothing: background), the clean boxes left unlabelled, and the
mean IoU of the matched boxes. The clean labels are read here only, never by the refinement.

    python benchmarks/refine_labels.py RUN_DIR [RUN_DIR ...] --root DATASET_ROOT
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from yolov5_coteach.noise_report import iou_matrix  # noqa: E402
from yolov5_coteach.refine import RefineConfig, refine_review  # noqa: E402


def label_quality(labels: dict[str, np.ndarray], clean: dict[str, np.ndarray]) -> dict:
    """Score label sets (``{image stem: (n, 5) cls cx cy w h}``) against the clean ones (module docstring).

    Examples:
        >>> c = {"a": np.array([[0, .5, .5, .2, .2], [1, .2, .2, .1, .1]])}
        >>> lq = label_quality({"a": np.array([[0, .5, .5, .2, .2], [0, .2, .2, .1, .1], [2, .9, .9, .05, .05]])}, c)
        >>> {k: lq[k] for k in ("tp50", "tp75", "wrong_class", "poor_box", "background", "missed")}
        {'tp50': 1, 'tp75': 1, 'wrong_class': 1, 'poor_box': 0, 'background': 1, 'missed': 1}
    """
    k = dict(tp50=0, tp75=0, wrong_class=0, poor_box=0, background=0, missed=0)
    ious = []
    for stem in sorted(set(labels) | set(clean)):
        a, c = labels.get(stem, np.zeros((0, 5))), clean.get(stem, np.zeros((0, 5)))
        if len(c) == 0:
            k["background"] += len(a)
            continue
        if len(a) == 0:
            k["missed"] += len(c)
            continue
        iou = iou_matrix(a, c)
        same = iou * (a[:, :1] == c[None, :, 0])
        used = set()
        for i in np.argsort(-same.max(1), kind="stable"):
            free = [j for j in np.argsort(-same[i], kind="stable") if j not in used]
            if free and same[i, free[0]] >= 0.5:
                used.add(free[0])
                ious.append(same[i, free[0]])
                k["tp50"] += 1
                k["tp75"] += int(same[i, free[0]] >= 0.75)
            elif iou[i].max() >= 0.5:
                k["wrong_class"] += 1
            elif iou[i].max() >= 0.1:
                k["poor_box"] += 1
            else:
                k["background"] += 1
        k["missed"] += len(c) - len(used)
    k["mean_iou"] = round(float(np.mean(ious)), 4) if ious else float("nan")
    return k


def read_labels(d: Path) -> dict[str, np.ndarray]:
    """Every YOLO txt of a folder by stem."""
    out = {}
    for f in sorted(d.glob("*.txt")):
        rows = [ln.split() for ln in f.read_text().splitlines() if ln.strip()]
        out[f.stem] = np.array(rows, float).reshape(-1, 5)
    return out


VARIANTS = {
    "noisy labels": RefineConfig(class_conf=None, rebox=False, add_conf=None),
    "class only": RefineConfig(rebox=False, add_conf=None),
    "box only (to the detection)": RefineConfig(class_conf=None, add_conf=None),
    "box only, to the raw detection": RefineConfig(class_conf=None, add_conf=None, rebox_debias=False),
    "box only, agree fix": RefineConfig(class_conf=None, add_conf=None, rebox_to="fix"),
    "box only, agree fix where both sure (0.5)": RefineConfig(class_conf=None, add_conf=None, rebox_to="fix",
                                                             rebox_conf=0.5),
    "box only, part of the way (rebox_full 0.5)": RefineConfig(class_conf=None, add_conf=None, rebox_full=0.5),
    "add only": RefineConfig(class_conf=None, rebox=False),
    "remove only (0.1)": RefineConfig(class_conf=None, rebox=False, add_conf=None, remove_conf=0.1),
    "defaults (class + box to the detection + add)": RefineConfig(),
    "defaults, the pair's size offset kept (session 39)": RefineConfig(rebox_debias=False),
    "defaults, box part of the way (rebox_full 0.5)": RefineConfig(rebox_full=0.5),
    "defaults + remove (0.1)": RefineConfig(remove_conf=0.1),
    "class + agree fix + add (session 35's defaults)": RefineConfig(rebox_to="fix"),
    "class + agree fix where both sure (0.5) + add": RefineConfig(rebox_to="fix", rebox_conf=0.5),
}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders with review.csv")
    p.add_argument("--root", type=Path, required=True, help="dataset root (with clean/labels/train)")
    a = p.parse_args()
    clean = read_labels(a.root / "clean" / "labels" / "train")
    noisy = read_labels(a.root / "labels" / "train")
    rows = []
    for run in a.runs:
        review = pd.read_csv(run / "review.csv")
        for name, cfg in VARIANTS.items():
            labels, counts = refine_review(review, cfg)
            got = {s: np.zeros((0, 5)) for s in noisy}
            got.update({Path(k).stem: np.array(v, float).reshape(-1, 5) for k, v in labels.items()})
            rows.append({"run": run.name, "labels": name, **label_quality(got, clean),
                         **{r: counts[r] for r in ("reclassed", "reboxed", "added", "removed")}})
    print(pd.DataFrame(rows).to_string(index=False))


if __name__ == "__main__":
    main()
