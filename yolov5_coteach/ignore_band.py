"""The ignore band: what the teacher half-saw is not taught as background (beyond the paper).

Pseudo labels keep the auto labels scored at least 0.3; everything under it is taught as background. But a VLM's
missed objects are often not unseen: OWLv2 scores many of them between 0.1 and 0.3, under the pseudo-label threshold.
Teaching such a place as background punishes the detector for finding an object the labels lack, the one kind of
label noise no box selection can touch (nothing is there to drop). The band turns every auto label whose best class
score is at least ``conf`` and that no pseudo label covers (IoU under ``cover_iou`` with each) into an *ignore
region* (``ignore_regions.py``): the background anchors inside it are left out of the loss; no box is added and
nothing else changes. A false box in the band costs only the background inside it, so a huge one (an open-vocabulary
detector scoring a whole street as "car") costs most of an image's background: boxes over ``max_area`` of the image
(0.4 by default) are never regions, and are counted (``too_large``).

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
MAX_AREA = 0.4  # a band box over this share of the image is no region: it would leave the image's background untaught
MANIFEST = "ignore_band.json"


def iou_cxcywh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) IoU of two sets of normalised ``cx cy w h`` boxes (torchvision's ``box_iou``)."""
    ta, tb = (box_convert(torch.as_tensor(np.asarray(v, np.float64).reshape(-1, 4)), "cxcywh", "xyxy") for v in (a, b))
    return box_iou(ta, tb).numpy()


def _uncovered(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, conf: float, cover_iou: float):
    """``(mask, best)``: which boxes score at least ``conf`` (their best class), have an extent, and overlap no label
    by ``cover_iou``; ``best`` their best scores."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    labels = np.asarray(labels, np.float64).reshape(-1, 4)
    best = np.asarray(scores, np.float64).reshape(len(boxes), -1).max(1, initial=0.0) if len(boxes) else np.zeros(0)
    cand = (best >= conf) & (boxes[:, 2] > 0) & (boxes[:, 3] > 0)
    if len(labels) and cand.any():
        cand &= ~(iou_cxcywh(boxes, labels) >= cover_iou).any(1)
    return cand, best


def band_regions(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, conf: float,
                 cover_iou: float = COVER_IOU, merge_iou: float = MERGE_IOU, max_area: float = MAX_AREA) -> np.ndarray:
    """The ignore regions of one image: its auto labels with best class score ≥ ``conf``, no larger than
    ``max_area``, that no label covers.

    Args:
        boxes (np.ndarray): (K, 4) auto-label boxes, normalised ``cx cy w h``.
        scores (np.ndarray): (K, C) their per-class scores.
        labels (np.ndarray): (N, 4) the image's (pseudo) label boxes, normalised ``cx cy w h``.
        conf (float): The band's floor; a box at or over it and not covered becomes a region.
        cover_iou (float): IoU with a label at or over which an auto label is that label's object.
        merge_iou (float): Band boxes overlapping a higher-scored band box more than this are dropped (one region
            each; torchvision's ``nms``).
        max_area (float): Boxes whose area (``w * h``, normalised) is over this share of the image are no region.

    Returns:
        (np.ndarray): (M, 4) regions, normalised ``cx cy w h``, best score first.

    Examples:
        >>> boxes = np.array([[.5, .5, .2, .2], [.2, .2, .1, .1], [.21, .2, .1, .1], [.8, .8, .1, .1]])
        >>> scores = np.array([[.9, 0], [.2, .1], [0, .15], [.05, .02]])
        >>> band_regions(boxes, scores, np.array([[.5, .5, .2, .2]]), 0.1).tolist()  # 0: labelled; 2 merged; 3 < 0.1
        [[0.2, 0.2, 0.1, 0.1]]
        >>> band_regions(np.array([[.5, .5, .9, .9]]), np.array([[.2]]), np.zeros((0, 4)), 0.1).tolist()  # 0.81 > 0.4
        []
    """
    return _band(boxes, scores, labels, conf, cover_iou, merge_iou, max_area)[0]


def too_large(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, conf: float, cover_iou: float = COVER_IOU,
              max_area: float = MAX_AREA) -> int:
    """How many of an image's auto labels ``band_regions`` leaves out for their size alone: scored at least ``conf``,
    covered by no label, but larger than ``max_area`` of the image (before the band's merge)."""
    return _band(boxes, scores, labels, conf, cover_iou, MERGE_IOU, max_area)[1]


def _band(boxes, scores, labels, conf: float, cover_iou: float, merge_iou: float, max_area: float):
    """``(band_regions, too_large)`` of one image in one pass (the IoU with the labels is the costly part)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    cand, best = _uncovered(boxes, scores, labels, conf, cover_iou)
    big = cand & (boxes[:, 2] * boxes[:, 3] > max_area)
    idx = np.nonzero(cand & ~big)[0]
    if not len(idx):
        return np.zeros((0, 4)), int(big.sum())
    # class-agnostic NMS among the band's boxes: overlapping ones are one region (best score first)
    keep = nms(box_convert(torch.as_tensor(boxes[idx]), "cxcywh", "xyxy"), torch.as_tensor(best[idx]), merge_iou)
    return boxes[idx[keep.numpy()]].reshape(-1, 4), int(big.sum())


def _check_area(max_area: float) -> float:
    if not 0.0 < float(max_area) <= 1.0:
        raise ValueError(f"ignore band: max_area must be in (0, 1] (a share of the image), got {max_area}")
    return float(max_area)


def _auto_files(root: Path, split: str) -> list[Path]:
    files = sorted((root / "auto_labels" / split).rglob("*.npz"))
    if not files:
        raise FileNotFoundError(f"no auto labels under {root / 'auto_labels' / split} (label the "
                                f"dataset with label_owlv2.py first, which writes them)")
    return files


def _auto_labelled(root: Path, split: str, files: list[Path], counts: dict, desc: str):
    """Yield ``(rel, boxes, scores, label boxes)`` per auto-labelled image, ``rel`` its path under the split as
    ``.txt``; an image without a label file (``no_labels``) or with an unreadable npz (``bad``, warned) is skipped
    and counted in ``counts``, a label line that does not parse too (``bad_label_lines``, the reader's warning)."""
    from tqdm import tqdm

    for f in tqdm(files, desc=desc, unit="image", leave=False):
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
            tqdm.write(f"WARNING {desc}: skipping {f}: {e}")
            continue
        rows, warnings = read_label_file(lab)  # only the boxes count: any class id will do
        for w in warnings:
            tqdm.write(f"WARNING {desc}: {w}")
        counts["bad_label_lines"] += len(warnings)
        yield rel, boxes, scores, np.array([r[1:] for r in rows]).reshape(-1, 4)


def write_band(root: str | Path, conf: float, split: str = "train", cover_iou: float = COVER_IOU,
               max_area: float = MAX_AREA) -> dict:
    """Write the ignore band of every auto-labelled image of a labelled dataset (``label_owlv2.py --out``) as its
    ``ignore_band/<split>/`` sidecars; return the counts (also written to ``ignore_band.json``).

    An auto-label file whose image has no label file is skipped and counted (``no_labels``); one that cannot be read
    (corrupt, wrong arrays) is skipped with a warning naming it and counted (``bad``). A label line that does not
    parse is skipped with the reader's ``file:line`` warning. An earlier band's sidecars that are not rewritten (no
    region this time) are removed. ``too_large`` counts the auto labels left out for their size alone (``max_area``).
    """
    root = Path(root)
    files = _auto_files(root, split)
    if not 0.0 < float(conf) < 1.0:
        raise ValueError(f"ignore band: conf must be in (0, 1), got {conf}")
    max_area = _check_area(max_area)
    man_path = root / MANIFEST
    side_dir = root / "ignore_band" / split
    before = {str(q.relative_to(root)) for q in side_dir.rglob("*.txt")} if side_dir.is_dir() else set()
    counts = {"images": 0, "regions": 0, "images_with_regions": 0, "too_large": 0, "no_labels": 0, "bad": 0,
              "bad_label_lines": 0}
    written = set()
    for rel, boxes, scores, labels in _auto_labelled(root, split, files, counts, "ignore band"):
        regions, big = _band(boxes, scores, labels, conf, cover_iou, MERGE_IOU, max_area)
        counts["too_large"] += big
        side = side_dir / rel
        if len(regions):
            write_text_atomic(side, "".join(" ".join(f"{v:.6f}" for v in r) + "\n" for r in regions))
            written.add(str(side.relative_to(root)))
            counts["images_with_regions"] += 1
        counts["images"] += 1
        counts["regions"] += len(regions)
    for stale in before - written:  # an earlier band's sidecars that this run did not write again
        (root / stale).unlink(missing_ok=True)
    write_text_atomic(man_path, json.dumps({"conf": float(conf), "cover_iou": float(cover_iou), "max_area": max_area,
                                            "split": split, "counts": counts, "sidecars": sorted(written)}, indent=1))
    return counts


def audit_band(root: str | Path, truth: str | Path, confs: list[float], split: str = "train",
               cover_iou: float = COVER_IOU, hit_iou: float = 0.5, max_area: float = MAX_AREA) -> list[dict]:
    """How much of the band is objects the pseudo labels missed, at each floor in ``confs``, against hand labels.

    ``truth`` is a folder of YOLO label files for some (or all) of the split's images, at the same relative paths as
    ``labels/<split>/`` (e.g. a few hundred images a person checked). Only images with a truth file are audited; the
    others are counted (``unaudited``). A truth object is *missed* when no pseudo label covers it (IoU under
    ``cover_iou`` with each, any class). At each floor: ``regions`` the band's regions in the audited images,
    ``on_missed`` those on a missed object (IoU ≥ ``hit_iou``), ``precision`` their share, ``missed`` the missed
    objects, ``in_band`` how many of them a region holds, ``recall`` that share (None where there is nothing to
    divide), ``too_large`` the auto labels left out for their size alone (``max_area``). Writes nothing:
    it is the evidence for choosing ``--conf`` and ``--max-area`` (or for not using the band), never read by
    training. Unreadable auto labels, label or truth lines are skipped and counted as in ``write_band``.

    Examples:
        >>> import tempfile, numpy as np
        >>> from pathlib import Path
        >>> from yolov5_coteach.labeller import save_npz_atomic
        >>> d = Path(tempfile.mkdtemp())
        >>> save_npz_atomic(d / "auto_labels/train/a.npz", boxes=np.array([[.2, .2, .1, .1], [.7, .7, .1, .1]]),
        ...                 scores=np.array([[.2], [.15]]))
        >>> write_text_atomic(d / "labels/train/a.txt", "")
        >>> write_text_atomic(d / "truth/a.txt", "0 0.2 0.2 0.1 0.1\\n")  # the first box is a missed object
        >>> [(r["conf"], r["regions"], r["precision"], r["recall"]) for r in audit_band(d, d / "truth", [0.1, 0.18])]
        [(0.1, 2, 0.5, 1.0), (0.18, 1, 1.0, 1.0)]
    """
    root, truth = Path(root), Path(truth)
    if not truth.is_dir():
        raise FileNotFoundError(f"truth label folder not found: {truth}")
    confs = sorted(float(c) for c in confs)
    if not confs or not all(0.0 < c < 1.0 for c in confs):
        raise ValueError(f"ignore band audit: every conf must be in (0, 1), got {confs}")
    max_area = _check_area(max_area)
    counts = {"images": 0, "unaudited": 0, "no_labels": 0, "bad": 0, "bad_label_lines": 0, "bad_truth_lines": 0}
    rows = [{"conf": c, "regions": 0, "on_missed": 0, "missed": 0, "in_band": 0, "too_large": 0} for c in confs]
    files, autos = _auto_files(root, split), root / "auto_labels" / split
    audited = [f for f in files if (truth / f.relative_to(autos).with_suffix(".txt")).is_file()]  # only these are read
    counts["unaudited"] = len(files) - len(audited)
    for rel, boxes, scores, labels in _auto_labelled(root, split, audited, counts, "band audit"):
        true, warnings = read_label_file(truth / rel)
        counts["bad_truth_lines"] += len(warnings)
        true = np.array([r[1:] for r in true]).reshape(-1, 4)
        true = true[~(iou_cxcywh(true, labels) >= cover_iou).any(1)]  # the missed ones (IoU is (n, 0) without labels)
        counts["images"] += 1
        for row in rows:
            regions, big = _band(boxes, scores, labels, row["conf"], cover_iou, MERGE_IOU, max_area)
            row["too_large"] += big
            hit = iou_cxcywh(regions, true) >= hit_iou
            row["regions"] += len(regions)
            row["missed"] += len(true)
            row["on_missed"] += int(hit.any(1).sum())
            row["in_band"] += int(hit.any(0).sum())
    for row in rows:
        row["precision"] = row["on_missed"] / row["regions"] if row["regions"] else None
        row["recall"] = row["in_band"] / row["missed"] if row["missed"] else None
        row.update(counts)
    return rows


def share_of_image(v: str) -> float:
    """``argparse`` type of ``--max-area``: a float in (0, 1]."""
    f = float(v)
    if not 0.0 < f <= 1.0:
        raise argparse.ArgumentTypeError(f"a share of the image must be in (0, 1], got {v}")
    return f


def band_floor(v: str) -> float:
    """``argparse`` type of a band floor (``--conf``, ``label_owlv2.py --ignore-conf``): a float in (0, 1)."""
    f = float(v)
    if not 0.0 < f < 1.0:
        raise argparse.ArgumentTypeError(f"a floor must be in (0, 1), got {v}")
    return f


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Write a labelled dataset's ignore band: auto labels scored at least "
                                            "--conf that no pseudo label covers become ignore regions")
    p.add_argument("--data", required=True, help="the labelled dataset's root (label_owlv2.py --out)")
    p.add_argument("--conf", type=band_floor, default=0.1,
                   help="the band's floor (the pseudo labels' threshold is its top)")
    p.add_argument("--cover-iou", type=float, default=COVER_IOU,
                   help="IoU with a pseudo label at which an auto label is that label's object")
    p.add_argument("--max-area", type=share_of_image, default=MAX_AREA,
                   help="auto labels larger than this share of the image are never regions (1: no limit)")
    p.add_argument("--split", default="train")
    p.add_argument("--audit", metavar="TRUTH", default=None,
                   help="write nothing: compare the band at each --confs floor with hand labels of (some of) the "
                        "split's images in this folder (same relative paths as labels/<split>/)")
    p.add_argument("--confs", type=band_floor, nargs="+", default=[0.05, 0.1, 0.15, 0.2, 0.25], help="floors to audit")
    return p


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def main(args: argparse.Namespace) -> dict | list[dict]:
    if args.audit is not None:
        rows = audit_band(args.data, args.audit, args.confs, args.split, args.cover_iou, max_area=args.max_area)
        c = rows[0]
        print(f"ignore band audit: {c['images']} images with hand labels ({c['unaudited']} without; skipped: "
              f"{c['no_labels']} without labels, {c['bad']} unreadable, {c['bad_truth_lines']} bad truth lines); "
              f"{c['missed']} hand-labelled objects no pseudo label covers")
        print(f"{'conf':>6} {'regions':>8} {'on missed':>10} {'precision':>10} {'recall':>8} {'too large':>10}")
        for r in rows:
            print(f"{r['conf']:>6g} {r['regions']:>8d} {r['on_missed']:>10d} {_pct(r['precision']):>10} "
                  f"{_pct(r['recall']):>8} {r['too_large']:>10d}")
        return rows
    counts = write_band(args.data, args.conf, args.split, args.cover_iou, args.max_area)
    print(f"ignore band: {counts['regions']} regions in {counts['images_with_regions']} of {counts['images']} images "
          f"({counts['too_large']} auto labels over {args.max_area:g} of the image left out; skipped: "
          f"{counts['no_labels']} without labels, {counts['bad']} unreadable)")
    return counts


def cli(argv=None):
    """Command-line entry point: a dataset without auto labels or a missing truth folder ends with its message, not a
    traceback; output piped into ``head`` ends it quietly."""
    from .console import run

    try:
        return run(main, get_args_parser().parse_args(argv))
    except FileNotFoundError as e:
        raise SystemExit(f"ignore band: error: {e}") from None


if __name__ == "__main__":
    cli()


__all__ = ["COVER_IOU", "MAX_AREA", "MERGE_IOU", "audit_band", "band_floor", "band_regions", "iou_cxcywh",
           "share_of_image", "too_large", "write_band"]
