"""Label-noise report: how noisy are pseudo labels, measured against ground truth for the same images.

Each pseudo box is matched to the ground-truth box it overlaps most (greedy by IoU, each GT used once):

- ``tight``: same class, IoU ≥ 0.75;  ``loose``: same class, 0.5 ≤ IoU < 0.75;
- ``shifted``: same class, 0.1 ≤ IoU < 0.5;  ``wrong_class``: another class, IoU ≥ 0.5;
- ``hallucinated``: IoU < 0.1 with every unmatched GT box (or another class with IoU < 0.5);
- ``missed``: GT boxes left unmatched at IoU ≥ 0.5.

The suggested ``--noise-rate`` is the share of pseudo boxes that are not ``tight`` or ``loose``: the positives
co-teaching should drop.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from .noise import read_label_file

KINDS = ("tight", "loose", "shifted", "wrong_class", "hallucinated")


def iou_matrix(a, b) -> np.ndarray:
    """IoU between two sets of normalised YOLO rows ``cls cx cy w h`` (lists or arrays), (len(a), len(b)).

    Examples:
        >>> iou_matrix([(0, .5, .5, .2, .2)], [(1, .5, .5, .2, .2), (0, .6, .5, .2, .2)]).round(4).tolist()
        [[1.0, 0.3333]]
    """
    import torch
    from torchvision.ops import box_convert, box_iou

    a, b = (np.asarray(v, np.float64).reshape(-1, 5) for v in (a, b))
    if not len(a) or not len(b):
        return np.zeros((len(a), len(b)))
    ta, tb = (box_convert(torch.from_numpy(v[:, 1:]), "cxcywh", "xyxy") for v in (a, b))
    return box_iou(ta, tb).numpy()


def classify_image(pseudo: list, gt: list) -> tuple[list[str], list[int]]:
    """Kind of each pseudo box and the indices of missed GT boxes for one image."""
    iou = iou_matrix(pseudo, gt)
    kinds = ["hallucinated"] * len(pseudo)
    used, good = set(), set()
    pairs = sorted(((iou[i, j], i, j) for i in range(len(pseudo)) for j in range(len(gt)) if iou[i, j] > 0), reverse=True)
    assigned = set()
    for v, i, j in pairs:
        if i in assigned or j in used:
            continue
        same = int(pseudo[i][0]) == int(gt[j][0])
        if same and v >= 0.75:
            k = "tight"
        elif same and v >= 0.5:
            k = "loose"
        elif same and v >= 0.1:
            k = "shifted"
        elif not same and v >= 0.5:
            k = "wrong_class"
        else:
            continue
        kinds[i] = k
        assigned.add(i)
        used.add(j)
        if v >= 0.5:
            good.add(j)  # found, whatever its class: a wrong class is counted once, as wrong_class
    missed = [j for j in range(len(gt)) if j not in good]
    return kinds, missed


def noise_report(pseudo_dir: str | Path, gt_dir: str | Path, names: dict | None = None) -> dict:
    """Noise statistics of the pseudo label files in ``pseudo_dir`` against same-named files in ``gt_dir``."""
    pseudo_dir, gt_dir = Path(pseudo_dir), Path(gt_dir)
    if not pseudo_dir.is_dir() or not gt_dir.is_dir():
        raise FileNotFoundError(f"label folder not found: {pseudo_dir if not pseudo_dir.is_dir() else gt_dir}")
    per_class = defaultdict(Counter)
    total, warnings, n_img = Counter(), [], 0
    for pf in sorted(pseudo_dir.glob("*.txt")):
        gf = gt_dir / pf.name
        if not gf.exists():
            warnings.append(f"{gf}: no ground truth for {pf.name}, skipped")
            continue
        pseudo, w1 = read_label_file(pf)
        gt, w2 = read_label_file(gf)
        warnings += w1 + w2
        kinds, missed = classify_image(pseudo, gt)
        n_img += 1
        for b, k in zip(pseudo, kinds):
            per_class[int(b[0])][k] += 1
            total[k] += 1
        for j in missed:
            per_class[int(gt[j][0])]["missed"] += 1
            total["missed"] += 1
        total["gt"] += len(gt)
        for b in gt:
            per_class[int(b[0])]["gt"] += 1
    n_pseudo = sum(total[k] for k in KINDS)
    noisy = sum(total[k] for k in ("shifted", "wrong_class", "hallucinated"))
    rate = noisy / n_pseudo if n_pseudo else 0.0
    label = (lambda c: names.get(c, c)) if names else (lambda c: c)
    return {
        "images": n_img,
        "pseudo_boxes": n_pseudo,
        "total": dict(total),
        "share": {k: (total[k] / n_pseudo if n_pseudo else 0.0) for k in KINDS},
        "missed_share": total["missed"] / total["gt"] if total["gt"] else 0.0,
        "per_class": {str(label(c)): dict(v) for c, v in sorted(per_class.items())},
        "suggested_noise_rate": round(min(rate, 0.9), 3),
        "warnings": warnings,
    }


def get_args_parser() -> argparse.ArgumentParser:
    """CLI arguments."""
    p = argparse.ArgumentParser(description="Measure pseudo-label noise against ground truth.")
    p.add_argument("--pseudo", required=True, help="folder of pseudo label .txt files")
    p.add_argument("--gt", required=True, help="folder of ground-truth .txt files (same names)")
    p.add_argument("--json", default=None, help="also write the report here")
    return p


def main(args: argparse.Namespace) -> dict:
    """Print the report and the suggested --noise-rate."""
    rep = noise_report(args.pseudo, args.gt)
    for w in rep["warnings"][:50]:
        print(f"WARNING {w}")
    print(f"images {rep['images']}  pseudo boxes {rep['pseudo_boxes']}  missed objects {rep['missed_share']:.1%}")
    for k, v in rep["share"].items():
        print(f"  {k:13s} {v:6.1%}")
    for c, v in rep["per_class"].items():
        print(f"  class {c}: {v}")
    print(f"suggested: --noise-rate {rep['suggested_noise_rate']}")
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1))
    return rep
