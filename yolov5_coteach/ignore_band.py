"""The ignore band: what the teacher half-saw is not taught as background (beyond the paper).

Pseudo labels keep the auto labels scored at least 0.3; everything under it is taught as background. But a VLM's
missed objects are often not unseen: OWLv2 scores many of them between 0.1 and 0.3, under the pseudo-label threshold.
Teaching such a place as background punishes the detector for finding an object the labels lack, the one kind of
label noise no box selection can touch (nothing is there to drop). The band turns every auto label whose best class
score is at least ``conf`` and that no pseudo label covers (IoU under ``cover_iou`` with each) into an *ignore
region* (``ignore_regions.py``): the background anchors inside it are left out of the loss; no box is added and
nothing else changes. A false box in the band costs only the background inside it.

``write_band`` writes the regions as the dataset's band sidecars (``ignore_band/train/<stem>.txt``, beside a
converter's ``ignore/``) from its auto labels (``auto_labels/train/<stem>.npz``, the labeller's output) and its
labels. The trainer leaves them out of the background like any ignore region, in every mode (plain training too),
but, unlike a DontCare region, lets the pair mine an object inside one (``ignore_regions.BAND_CLASS``). It reads only
what the labeller wrote, never a clean label.

    python -m yolov5_coteach.ignore_band --data runs/label/kitti --conf 0.1

A rerun with another ``conf`` replaces the band (``ignore_band.json`` records the last one); ``ignore/`` is never
touched.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torchvision.ops import box_convert, box_iou, nms

from .noise import read_label_file, write_text_atomic

COVER_IOU = 0.5  # an auto label overlapping a pseudo label this much is that label's object, not a missed one
MERGE_IOU = 0.7  # band boxes overlapping each other this much are one region (the higher-scored is kept)
MANIFEST = "ignore_band.json"


def iou_cxcywh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) IoU of two sets of normalised ``cx cy w h`` boxes (torchvision's ``box_iou``)."""
    ta, tb = (box_convert(torch.as_tensor(np.asarray(v, np.float64).reshape(-1, 4)), "cxcywh", "xyxy") for v in (a, b))
    return box_iou(ta, tb).numpy()


def band_regions(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, conf: float,
                 cover_iou: float = COVER_IOU, merge_iou: float = MERGE_IOU) -> np.ndarray:
    """The ignore regions of one image: its auto labels with best class score ≥ ``conf`` that no label covers.

    Args:
        boxes (np.ndarray): (K, 4) auto-label boxes, normalised ``cx cy w h``.
        scores (np.ndarray): (K, C) their per-class scores.
        labels (np.ndarray): (N, 4) the image's (pseudo) label boxes, normalised ``cx cy w h``.
        conf (float): The band's floor; a box at or over it and not covered becomes a region.
        cover_iou (float): IoU with a label at or over which an auto label is that label's object.
        merge_iou (float): Band boxes overlapping a higher-scored band box more than this are dropped (one region
            each; torchvision's ``nms``).

    Returns:
        (np.ndarray): (M, 4) regions, normalised ``cx cy w h``, best score first.

    Examples:
        >>> boxes = np.array([[.5, .5, .2, .2], [.2, .2, .1, .1], [.21, .2, .1, .1], [.8, .8, .1, .1]])
        >>> scores = np.array([[.9, 0], [.2, .1], [0, .15], [.05, .02]])
        >>> band_regions(boxes, scores, np.array([[.5, .5, .2, .2]]), 0.1).tolist()  # 0: labelled; 2 merged; 3 < 0.1
        [[0.2, 0.2, 0.1, 0.1]]
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    labels = np.asarray(labels, np.float64).reshape(-1, 4)
    best = np.asarray(scores, np.float64).reshape(len(boxes), -1).max(1, initial=0.0) if len(boxes) else np.zeros(0)
    cand = (best >= conf) & (boxes[:, 2] > 0) & (boxes[:, 3] > 0)
    if len(labels) and cand.any():
        cand &= ~(iou_cxcywh(boxes, labels) >= cover_iou).any(1)
    idx = np.nonzero(cand)[0]
    if not len(idx):
        return np.zeros((0, 4))
    # class-agnostic NMS among the band's boxes: overlapping ones are one region (best score first)
    keep = nms(box_convert(torch.as_tensor(boxes[idx]), "cxcywh", "xyxy"), torch.as_tensor(best[idx]), merge_iou)
    return boxes[idx[keep.numpy()]].reshape(-1, 4)


def write_band(root: str | Path, conf: float, split: str = "train", cover_iou: float = COVER_IOU) -> dict:
    """Write the ignore band of every auto-labelled image of a labelled dataset (``label_owlv2.py --out``) as its
    ``ignore_band/<split>/`` sidecars; return the counts (also written to ``ignore_band.json``).

    An auto-label file whose image has no label file is skipped and counted (``no_labels``); one that cannot be read
    (corrupt, wrong arrays) is skipped with a warning naming it and counted (``bad``). A label line that does not
    parse is skipped with the reader's ``file:line`` warning. An earlier band's sidecars that are not rewritten (no
    region this time) are removed.
    """
    root = Path(root)
    files = sorted((root / "auto_labels" / split).rglob("*.npz"))
    if not files:
        raise FileNotFoundError(f"ignore band: no auto labels under {root / 'auto_labels' / split} (label the "
                                f"dataset with label_owlv2.py first, which writes them)")
    if not 0.0 < float(conf) < 1.0:
        raise ValueError(f"ignore band: conf must be in (0, 1), got {conf}")
    man_path = root / MANIFEST
    side_dir = root / "ignore_band" / split
    before = {str(q.relative_to(root)) for q in side_dir.rglob("*.txt")} if side_dir.is_dir() else set()
    from tqdm import tqdm

    counts = {"images": 0, "regions": 0, "images_with_regions": 0, "no_labels": 0, "bad": 0, "bad_label_lines": 0}
    written = set()
    for f in tqdm(files, desc="ignore band", unit="image", leave=False):
        rel = f.relative_to(root / "auto_labels" / split).with_suffix(".txt")
        lab = root / "labels" / split / rel
        if not lab.is_file():
            counts["no_labels"] += 1
            continue
        try:
            with np.load(f) as z:
                boxes = np.asarray(z["boxes"], np.float32).reshape(-1, 4)
                scores = np.asarray(z["scores"], np.float32)
            scores = scores.reshape(len(boxes), -1) if len(boxes) else np.zeros((0, 1), np.float32)  # none found
        except Exception as e:  # a corrupt or foreign file: skipped, never the whole run
            counts["bad"] += 1
            tqdm.write(f"WARNING ignore band: skipping {f}: {e}")
            continue
        rows, warnings = read_label_file(lab)  # only the boxes count: any class id will do
        for w in warnings:
            tqdm.write(f"WARNING ignore band: {w}")
        counts["bad_label_lines"] += len(warnings)
        regions = band_regions(boxes, scores, np.array([r[1:] for r in rows]).reshape(-1, 4), conf, cover_iou)
        side = side_dir / rel
        if len(regions):
            write_text_atomic(side, "".join(" ".join(f"{v:.6f}" for v in r) + "\n" for r in regions))
            written.add(str(side.relative_to(root)))
            counts["images_with_regions"] += 1
        counts["images"] += 1
        counts["regions"] += len(regions)
    for stale in before - written:  # an earlier band's sidecars that this run did not write again
        (root / stale).unlink(missing_ok=True)
    write_text_atomic(man_path, json.dumps({"conf": float(conf), "cover_iou": float(cover_iou), "split": split,
                                            "counts": counts, "sidecars": sorted(written)}, indent=1))
    return counts


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Write a labelled dataset's ignore band: auto labels scored at least "
                                            "--conf that no pseudo label covers become ignore regions")
    p.add_argument("--data", required=True, help="the labelled dataset's root (label_owlv2.py --out)")
    p.add_argument("--conf", type=float, default=0.1, help="the band's floor (the pseudo labels' threshold is its top)")
    p.add_argument("--cover-iou", type=float, default=COVER_IOU,
                   help="IoU with a pseudo label at which an auto label is that label's object")
    p.add_argument("--split", default="train")
    return p


def main(args: argparse.Namespace) -> dict:
    counts = write_band(args.data, args.conf, args.split, args.cover_iou)
    print(f"ignore band: {counts['regions']} regions in {counts['images_with_regions']} of {counts['images']} images "
          f"(skipped: {counts['no_labels']} without labels, {counts['bad']} unreadable)")
    return counts


def cli(argv=None):
    main(get_args_parser().parse_args(argv))


if __name__ == "__main__":
    cli()


__all__ = ["COVER_IOU", "MERGE_IOU", "band_regions", "iou_cxcywh", "write_band"]
