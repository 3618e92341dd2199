"""Why does dropping help or hurt on a noise profile? Reads a run's review queue against the demo's noise record.

For every train box of a demo-generated dataset the injector knows its noise tag and (unless hallucinated) its clean
twin. Joined with ``review.csv`` (what the pair dropped at the final forget rate), this prints per tag the share of
boxes dropped by f and g, per tag and labelled class the share dropped by either (where the fixed budget r̂ goes:
clean boxes of a hard class, or the noisy ones), and for loose boxes the mean IoU with their clean box among the
dropped and the kept (does the selection pick the loosest?), the review's suggested fix (the ``agree`` gate of box
correction, offline: the share of each tag it moves, and each tag's mean IoU with its clean box before and after the
fix), what relabelling the dropped boxes would do (``--relabel-conf``, offline: a box either model drops whose two
best-overlapping detections name the same other class at ≥ ``--relabel-conf``: per tag how many, and for wrong-class
boxes how often that class is the true one), the same reading over every box, dropped or kept (``class_correct``:
what ``--class-correct`` at ``--class-conf`` would rename on the final pair), what reboxing the dropped boxes would
do (``--rebox-conf``, offline: a box either model drops that the review's ``rebox_*`` box would keep: per tag how
many, and each tag's mean IoU with its clean box before and after), which dropped boxes would keep their box terms
(``--extent-iou``, offline: a box either model drops whose two best-overlapping detections, of any class, are each at
≥ ``--extent-conf`` and cover it at IoU ≥ ``--extent-iou``: per tag how many, and how many of those both detections
also name as one other class, ``--extent-class other``), plus the share of confident
unlabelled detections that are real missed objects. ``separability``: per labelled class and noise tag, the AUC with
which a reading of the final pair ranks that tag's boxes as more suspect than the class's clean boxes (0.5: no
signal, 1: every noisy box above every clean one): the selection score (the mean of ``score_f`` / ``score_g``, what
the ranking sorts), the pair's mean confidence in the labelled class (low = suspect) and the IoU of the box with the
pair's best-overlapping detections (low = suspect; none = 0). ``queue``: how well the review queue's order finds the
noisy boxes, for the peer-score ranks alone and for the package's ``suspect`` (``review.label_suspicion``, which adds
the pair's doubt about a box's extent), both recomputed from the queue's columns, side by side: the AUC over all
boxes, the share of noisy boxes among the first 100, 300 and N (N the number of noisy boxes), and the AUC per tag.

    python benchmarks/why_dropped.py RUN_DIR DATASET_ROOT
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd


def iou_xywh(a, b) -> float:
    """IoU of two normalised ``cx cy w h`` boxes."""
    ax1, ay1, ax2, ay2 = a[0] - a[2] / 2, a[1] - a[3] / 2, a[0] + a[2] / 2, a[1] + a[3] / 2
    bx1, by1, bx2, by2 = b[0] - b[2] / 2, b[1] - b[3] / 2, b[0] + b[2] / 2, b[1] + b[3] / 2
    iw, ih = max(0.0, min(ax2, bx2) - max(ax1, bx1)), max(0.0, min(ay2, by2) - max(ay1, by1))
    inter = iw * ih
    return inter / (a[2] * a[3] + b[2] * b[3] - inter + 1e-12)


def read_boxes(p: Path) -> list[tuple[float, ...]]:
    return [tuple(float(x) for x in ln.split()) for ln in p.read_text().splitlines() if ln.strip()] if p.exists() else []


def analyse(run: Path, root: Path, relabel_conf: float = 0.5, extent_iou: float = 0.7,
            extent_conf: float = 0.5) -> dict:
    """Per-tag drop shares, IoU-to-clean of dropped vs kept loose boxes, and what the unlabelled detections are."""
    df = pd.read_csv(run / "review.csv")
    log = json.loads((root / "noise.json").read_text())["images"]
    rows = []
    for i, r in df[df.kind == "label"].iterrows():
        stem = Path(r["image"]).stem
        rec = log.get(stem)
        if rec is None:
            continue
        tags = rec["tags"]
        j = int(r["box"])
        noisy = read_boxes(root / "labels" / "train" / f"{stem}.txt")
        clean = read_boxes(root / "clean" / "labels" / "train" / f"{stem}.txt")
        missed = [tuple(m) for m in rec["missed"]]
        kept_clean = [c for c in clean if not any(np.allclose(c, m) for m in missed)]
        twin = j < len(kept_clean) and j < len(noisy) and tags[j] != "halluc" and tags[j] != "background"
        iou = iou_xywh(noisy[j][1:], kept_clean[j][1:]) if twin else float("nan")
        fixed = (iou_xywh((r["fix_cx"], r["fix_cy"], r["fix_w"], r["fix_h"]), kept_clean[j][1:])
                 if twin and "fix_cx" in r and not pd.isna(r["fix_cx"]) else float("nan"))
        rebox = (iou_xywh((r["rebox_cx"], r["rebox_cy"], r["rebox_w"], r["rebox_h"]), kept_clean[j][1:])
                 if twin and "rebox_cx" in r and not pd.isna(r["rebox_cx"]) else float("nan"))
        reboxable = "rebox_cx" in r and not pd.isna(r["rebox_cx"])
        agreed = _agreed_class(r, relabel_conf)
        extent = _confirmed_extent(r, extent_iou, extent_conf)
        named_other = _named_other(r)
        rows.append({"row": i, "tag": tags[j] if j < len(tags) else "?", "cls": int(r["cls"]),
                     "true_cls": int(kept_clean[j][0]) if twin else -1, "agreed_cls": agreed,
                     "dropped_f": bool(r["dropped_f"]), "dropped_g": bool(r["dropped_g"]),
                     "iou_clean": iou, "iou_fixed": fixed, "iou_rebox": rebox, "reboxable": reboxable,
                     "extent": extent, "named_other": named_other,
                     "fix_weight": float(r.get("fix_weight", float("nan")))})
    t = pd.DataFrame(rows)
    out = {"boxes": len(t), "by_tag": {}}
    for tag, g in t.groupby("tag"):
        out["by_tag"][tag] = {"n": len(g), "dropped_f": round(g.dropped_f.mean(), 3), "dropped_g": round(g.dropped_g.mean(), 3)}
        if g.iou_fixed.notna().any():  # the suggested fix: how many move, and closer to the clean box or not
            out["by_tag"][tag].update({"fixed": round(float((g.fix_weight > 0).mean()), 3),
                                       "iou_clean_label": round(float(g.iou_clean.mean()), 3),
                                       "iou_clean_fixed": round(float(g.iou_fixed.mean()), 3)})
    either = t.dropped_f | t.dropped_g
    out["by_tag_class"] = {tag: {int(c): {"n": len(gc), "dropped_any": round(float(either[gc.index].mean()), 3)}
                                 for c, gc in g.groupby("cls")} for tag, g in t.groupby("tag")}
    loose = t[t.tag.str.contains("loose")]
    if len(loose):
        out["loose_iou_dropped"] = round(loose[loose.dropped_f].iou_clean.mean(), 3)
        out["loose_iou_kept"] = round(loose[~loose.dropped_f].iou_clean.mean(), 3)
    renamed = (t.agreed_cls >= 0) & (t.agreed_cls != t.cls)  # both detections name the same other class
    # relabel: only boxes either model drops; class correction: every box
    for key, moved in (("relabel", renamed & (t.dropped_f | t.dropped_g)), ("class_correct", renamed)):
        out[key] = {"conf": relabel_conf, "by_tag": {tag: round(float(moved[g.index].mean()), 3)
                                                     for tag, g in t.groupby("tag")}}
        wrong = moved & t.tag.str.contains("wrong")
        if wrong.any():  # of the wrong-class boxes it would rename, the share given their true class
            out[key]["wrong_to_true"] = round(float((t.agreed_cls[wrong] == t.true_cls[wrong]).mean()), 3)
    if "rebox_cx" in df:  # rebox: only boxes either model drops, kept on the pair's box
        moved = t.reboxable & (t.dropped_f | t.dropped_g)
        out["rebox"] = {"by_tag": {}}
        for tag, g in t.groupby("tag"):
            m = moved[g.index]
            row = {"n": int(m.sum()), "share": round(float(m.mean()), 3)}
            if m.any() and g.iou_rebox[m].notna().any():  # boxes with a clean twin: closer to it, or not
                row.update({"iou_clean_label": round(float(g.iou_clean[m].mean()), 3),
                            "iou_clean_rebox": round(float(g.iou_rebox[m].mean()), 3)})
            out["rebox"]["by_tag"][tag] = row
    if {"det_iou_f", "det_iou_g"} <= set(df.columns):  # extent: only boxes either model drops keep their box terms
        kept_box = t.extent & (t.dropped_f | t.dropped_g)
        out["extent"] = {"iou": extent_iou, "conf": extent_conf,
                         "by_tag": {tag: {"n": int(kept_box[g.index].sum()),
                                          "other": int((kept_box & t.named_other)[g.index].sum()),
                                          "of_dropped": int((g.dropped_f | g.dropped_g).sum())}
                                    for tag, g in t.groupby("tag")}}
    for k, v in readings(df.loc[t.row]).items():
        t[k] = v
    out["separability"] = separability(t)
    if {"score_f", "score_g", *DET_COLUMNS} <= set(df.columns):
        out["queue"] = queue_order(df.loc[t.row], t.tag.to_numpy())  # the labels of images the record knows
    un = df[df.kind == "unlabelled"]
    if len(un):  # is a confident unlabelled detection one of the missed objects?
        hit = 0
        for _, r in un.iterrows():
            m = log.get(Path(r["image"]).stem, {}).get("missed", [])
            box = (r["cx"], r["cy"], r["w"], r["h"])
            hit += any(iou_xywh(box, mm[1:]) >= 0.5 and int(mm[0]) == int(r["cls"]) for mm in m)
        out["unlabelled"] = {"n": len(un), "are_missed_objects": round(hit / len(un), 3)}
    return out


def auc(suspicion, noisy) -> float:
    """How often a noisy box reads more suspect than a clean one (ties count half): the ROC AUC; NaN without both.

    Examples:
        >>> auc([0.9, 0.2, 0.5, 0.1], [True, False, True, False])  # every noisy box above every clean one
        1.0
        >>> auc([0.9, 0.5, 0.5, 0.1], [True, True, False, False])  # the 0.5 tie counts half: 3.5 of 4 pairs
        0.875
    """
    x = pd.Series(np.asarray(suspicion, dtype=float))
    y = np.asarray(noisy, dtype=bool)
    ok = x.notna().to_numpy()
    x, y = x[ok], y[ok]
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = x.rank().to_numpy()
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


READINGS = {"score": "the selection score", "low_conf": "1 - the pair's confidence in the labelled class",
            "low_iou": "1 - the IoU with the pair's best-overlapping detections"}
DET_COLUMNS = ("cls", "det_cls_f", "det_conf_f", "det_iou_f", "det_cls_g", "det_conf_g", "det_iou_g")


def readings(lab: pd.DataFrame) -> dict:
    """The suspicion readings of the queue's labels (``READINGS``; ``review.pair_view``), those its columns allow."""
    from yolov5_coteach.review import pair_view

    out = {}
    if {"score_f", "score_g"} <= set(lab.columns):
        out["score"] = (lab["score_f"].to_numpy(float) + lab["score_g"].to_numpy(float)) / 2
    if set(DET_COLUMNS) <= set(lab.columns):
        conf_f, conf_g, iou = pair_view(*(lab[k].to_numpy(float) for k in DET_COLUMNS))
        out.update(low_conf=1.0 - (conf_f + conf_g) / 2, low_iou=1.0 - iou)
    return out


def queue_order(lab: pd.DataFrame, tags: np.ndarray) -> dict:
    """``{order: {auc, first_100, first_300, first_n, by_tag}}`` for the queue's labels (``lab``, one tag per row)
    sorted by the peer-score ranks alone (``score_ranks``) and by ``suspect``."""
    from yolov5_coteach.review import label_suspicion, rank01

    c = {k: lab[k].to_numpy(float) for k in ("score_f", "score_g", *DET_COLUMNS)}
    orders = {"score_ranks": (rank01(c["score_f"]) + rank01(c["score_g"])) / 2, "suspect": label_suspicion(*c.values())}
    noisy = tags != "clean"
    out = {}
    for name, v in orders.items():
        first = noisy[np.argsort(-v, kind="stable")]
        row = {"auc": round(auc(v, noisy), 3)}
        for k, n in (("first_100", 100), ("first_300", 300), ("first_n", int(noisy.sum()))):
            row[k] = round(float(first[:n].mean()), 3) if n else float("nan")
        row["by_tag"] = {t: round(auc(v[(tags == t) | ~noisy], noisy[(tags == t) | ~noisy]), 3)
                         for t in sorted(set(tags[noisy]))}
        out[name] = row
    return out


def separability(t: pd.DataFrame) -> dict:
    """``{cls: {tag: {reading: AUC}}}``: each noise tag's boxes against the same class's clean boxes (module docstring);
    ``n`` is the tag's count. A class without clean or without noisy boxes, or a reading the queue lacks, is left
    out."""
    out = {}
    for c, g in t.groupby("cls"):
        clean = g[g.tag == "clean"]
        if not len(clean) or (g.tag == "clean").all():
            continue
        out[int(c)] = {}
        for tag, gt in g[g.tag != "clean"].groupby("tag"):
            both = pd.concat([clean, gt])
            row = {"n": len(gt)}
            for k in READINGS:
                if k not in both:
                    continue
                a = auc(both[k], both.tag != "clean")
                if not np.isnan(a):
                    row[k] = round(a, 3)
            out[int(c)][tag] = row
    return out


def _agreed_class(r, conf: float) -> int:
    """The class both models' best-overlapping detections of a label name, each at >= ``conf`` (else -1)."""
    try:
        cf, cg = float(r["det_conf_f"]), float(r["det_conf_g"])
        kf, kg = int(r["det_cls_f"]), int(r["det_cls_g"])
    except (KeyError, TypeError, ValueError):  # no detection (NaN) or an old queue without the columns
        return -1
    return kf if kf == kg and min(cf, cg) >= conf else -1


def _named_other(r) -> bool:
    """Both models' best-overlapping detections of a label name one class, and not the label's (the reading of
    ``--extent-class other``; ``correction.agreed_other_class``, its confidence gate left to the extent's)."""
    try:
        kf, kg = int(r["det_cls_f"]), int(r["det_cls_g"])
    except (KeyError, TypeError, ValueError):  # no detection (NaN) or an old queue without the columns
        return False
    return kf == kg != int(r["cls"])


def _confirmed_extent(r, min_iou: float, min_conf: float) -> bool:
    """Both models' best-overlapping detections of a label, whatever their class, at >= ``min_conf`` and covering it
    at IoU >= ``min_iou`` (``correction.confirmed_extents`` on the final pair's detections)."""
    try:
        conf = min(float(r["det_conf_f"]), float(r["det_conf_g"]))
        iou = min(float(r["det_iou_f"]), float(r["det_iou_g"]))
    except (KeyError, TypeError, ValueError):
        return False
    return conf >= min_conf and iou >= min_iou  # NaN (no detection) compares False


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("run", type=Path)
    p.add_argument("root", type=Path)
    p.add_argument("--relabel-conf", type=float, default=0.5, help="confidence both detections need (relabel reading)")
    p.add_argument("--extent-iou", type=float, default=0.7, help="IoU both detections need (extent reading)")
    p.add_argument("--extent-conf", type=float, default=0.5, help="confidence both detections need (extent reading)")
    a = p.parse_args()
    print(json.dumps(analyse(a.run, a.root, a.relabel_conf, a.extent_iou, a.extent_conf), indent=1))
