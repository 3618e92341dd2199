"""The review queue (issue 12): what the pair decided about every train box, worst first, for a person to fix.

At the end of a co-teaching run (``review: true``, the default for pairs) both EMA models score every train image
without augmentation. For each labelled box the queue holds each model's selection score as judged by its peer
(``l_sel`` of the peer at the model's own positives, as in training), whether that score falls in the final forget
rate's top share over the whole train set (``dropped_f`` / ``dropped_g``: the global reading of the per-batch
selection, per labelled class under ``select_balance=class``, on scores divided by their class's median under
``select_balance=median``; with ``class_rates`` each class keeps its last epoch's share of those drops, its worst
boxes (``selection.scale_drops``); under ``drop_rule=both`` a box counts as dropped by both only where both readings
drop it; with ``select_judges=max`` and judges taken, ``judge_f`` / ``judge_g`` hold the score of the peer's frozen judge
and ``score_*`` the larger of the two ranks of the class-centred scores (in [0, 1]), as that selection ranks them; a
box with no positive anchor has no score, is never trained on and is not counted as dropped, but ranks as most
suspect; with ``select_memory`` ``memory_f`` / ``memory_g`` hold the running mean of the peer's training scores of the
box — what that selection ranks — and ``score_*`` and the verdicts follow them), and each model's best-overlapping
detection (class, confidence, IoU with the label, box): a suggested correction; where both name the labelled class,
``det_iou_fg`` is the IoU of the two detections with each other (how well the pair agrees with itself there).
``fix_*`` is the label moved by the ``agree`` gate of box correction (``correction.agreement_weights``, full strength,
``agree_margin`` of the run) toward the mean of both models' detections where both name the labelled class:
``fix_weight`` 0 where the models fit the label, up to 1 where they agree with each other well away from it (a loose box). ``rebox_*`` is the box that
``--rebox-conf`` keeps a *dropped* label on (``correction.rebox_dropped`` on the two detections, at the run's
``rebox_conf``, 0.5 when it is off), given for every label the rule would accept, dropped or not; empty elsewhere.
It also lists every *confident unlabelled detection*: both models detect the same class there (confidence ≥
``review_conf``, IoU ≥ 0.5 between them) and no label overlaps it (IoU < 0.3): a likely missed object.

``review.csv`` (pandas-readable, image paths relative to the dataset root, boxes normalised ``cx cy w h`` of the
original image) is sorted by ``suspect``: for labels the mean of both peer-score ranks, raised to the rank of the
pair's doubt about the box's extent where both models see its class there with boxes that do not cover it
(``label_suspicion``: a loose box); for unlabelled detections the pair's mean confidence (they come first when
confident). Render the worst as a contact sheet::

    python -m yolov5_coteach.review runs/coteach/exp/review.csv --top 48 --out review.jpg
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

import numpy as np
import torch

from .compat import global_rng_kept, letterbox_to_original, train_split_loader, xywh2xyxy, xyxy2xywh
from .correction import agreement_weights, blend, rebox_dropped
from .memory import remembered_scores, trainer_memory
from .selection import center_per_group, normalized_rank, scale_drops, strata_groups

COLUMNS = ("kind", "image", "box", "cls", "cx", "cy", "w", "h", "score_f", "score_g", "judge_f", "judge_g",
           "memory_f", "memory_g",
           "dropped_f", "dropped_g", "det_cls_f", "det_conf_f", "det_iou_f", "det_cls_g", "det_conf_g", "det_iou_g",
           "det_iou_fg", "det_cx", "det_cy", "det_w", "det_h", "fix_cx", "fix_cy", "fix_w", "fix_h", "fix_weight",
           "rebox_cx", "rebox_cy", "rebox_w", "rebox_h", "suspect")


def rank01(x: np.ndarray) -> np.ndarray:
    """Ranks scaled to [0, 1] (NaN → 1: unrankable counts as most suspect).

    Examples:
        >>> rank01(np.array([0.3, np.nan, 0.1])).tolist()
        [0.5, 1.0, 0.0]
    """
    x = np.where(np.isnan(x), np.inf, x)
    r = np.empty(len(x))
    r[np.argsort(x, kind="stable")] = np.arange(len(x))
    return r / max(len(x) - 1, 1)


# A label both models detect as its class (each at >= EXTENT_CONF) with boxes that cover it at a mean IoU under
# EXTENT_IOU: the pair sees the object and doubts its extent (a loose box), which its selection score hardly shows.
EXTENT_CONF, EXTENT_IOU = 0.3, 0.7


def pair_view(cls, det_cls_f, det_conf_f, det_iou_f, det_cls_g, det_conf_g, det_iou_g):
    """``(conf_f, conf_g, iou)`` of each label from the review's detection columns: each model's confidence in the
    labelled class at its best-overlapping detection (0 where that detection is of another class, or there is none),
    and the mean IoU of the two detections with the label (NaN, no detection, reads as 0)."""
    cls = np.asarray(cls)
    own = [np.where(np.asarray(k) == cls, np.nan_to_num(np.asarray(c, float)), 0.0)
           for k, c in ((det_cls_f, det_conf_f), (det_cls_g, det_conf_g))]
    iou = (np.nan_to_num(np.asarray(det_iou_f, float)) + np.nan_to_num(np.asarray(det_iou_g, float))) / 2
    return own[0], own[1], iou


def label_suspicion(score_f, score_g, cls, det_cls_f, det_conf_f, det_iou_f, det_cls_g, det_conf_g, det_iou_g):
    """The review's ``suspect`` of each label: the mean of its two peer-score ranks (``rank01``), raised to the rank
    of its *extent doubt* where the pair sees the object but not its extent.

    The extent doubt is ``min(conf_f, conf_g) · (1 − mean IoU)``: each model's confidence in the labelled class at its
    best-overlapping detection (0 where that detection is of another class, or there is none), times how far the two
    detections are from covering the label. It counts only where both confidences are at least ``EXTENT_CONF`` and the
    mean IoU is under ``EXTENT_IOU``; elsewhere the score ranks decide alone. On the demo's mix the final pair's
    selection score ranks loose boxes above clean ones with an AUC of 0.59–0.68, its detections' IoU with 0.98–1.00
    (cars and signs; ``benchmarks/why_dropped.py``, ``separability``). NaN (no detection) reads as 0.

    Examples:
        >>> n = np.nan
        >>> s = label_suspicion(np.array([0.1, 0.2, 0.3, 0.9]), np.array([0.1, 0.2, 0.3, 0.9]), np.array([0, 0, 0, 0]),
        ...                     np.array([0, 0, 0, n]), np.array([0.9, 0.9, 0.8, n]), np.array([0.9, 0.5, 0.85, n]),
        ...                     np.array([0, 0, 1, n]), np.array([0.9, 0.8, 0.9, n]), np.array([0.9, 0.5, 0.85, n]))
        >>> s.round(3).tolist()  # the second box: both see a car at 0.8+ with IoU 0.5, the largest doubt (0.4)
        [0.0, 1.0, 0.667, 1.0]
    """
    base = (rank01(np.asarray(score_f, float)) + rank01(np.asarray(score_g, float))) / 2
    conf_f, conf_g, iou = pair_view(cls, det_cls_f, det_conf_f, det_iou_f, det_cls_g, det_conf_g, det_iou_g)
    seen = np.minimum(conf_f, conf_g)
    doubt = rank01(seen * (1.0 - iou))
    return np.where((seen >= EXTENT_CONF) & (iou < EXTENT_IOU), np.maximum(base, doubt), base)


def judged_scores(live: np.ndarray, judge: np.ndarray, cls: np.ndarray, balance: str = "none"):
    """``select_judges=max`` over a whole set of boxes: the peer's and the judge's scores, each divided by its class's
    median (``balance`` ``median`` or ``class``; one median for ``none``) and ranked in [0, 1], the larger rank kept,
    as the selection ranks them. Returns the scores and the ``balance`` to give ``drop_verdicts`` for them (already
    centred: ``none``, or ``class`` to keep the quota per class).

    Examples:
        >>> s, b = judged_scores(np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.9, 0.8, 1.0, 0.7]), np.zeros(4, int))
        >>> s.round(3).tolist(), b
        ([0.667, 0.333, 1.0, 1.0], 'none')
    """
    groups = None if balance == "none" or not len(cls) else torch.from_numpy(np.asarray(cls))
    ranks = []
    for x in (live, judge):
        x = torch.from_numpy(np.asarray(x, float))
        ranks.append(normalized_rank(center_per_group(x, groups=groups, min_count=1), ~x.isnan()))
    s = torch.maximum(*ranks).double().numpy()
    s[np.isnan(np.asarray(live, float))] = np.nan  # a box with no positive stays unscored
    return s, ("class" if balance == "class" else "none")


@torch.no_grad()
def drop_verdicts(scores: np.ndarray, cls: np.ndarray, rate: float, balance: str = "none") -> np.ndarray:
    """Which boxes the forget rate drops when the whole train set is one mini-batch (the review's global reading).

    The boxes whose score is above the ``1 − rate`` quantile: of all boxes (``balance="none"``, the paper), of each
    labelled class apart (``"class"``), or of all boxes on scores divided by their class's median (``"median"``,
    ``selection.center_per_group``; every class its own median, however few its boxes), as the selection ranks them
    in training. A NaN score (a box with no positive) is never dropped.

    Examples:
        >>> s, c = np.array([1.0, 2.0, 7.0, 8.0, 10.0, 11.0, 12.0, 13.0]), np.array([0, 0, 0, 0, 1, 1, 1, 1])
        >>> drop_verdicts(s, c, 0.25).nonzero()[0].tolist()  # the class with larger scores
        [6, 7]
        >>> drop_verdicts(s, c, 0.25, "class").nonzero()[0].tolist()  # the worst of each class
        [3, 7]
        >>> drop_verdicts(s, c, 0.25, "median").nonzero()[0].tolist()  # 7 / 2 and 8 / 2 stand out in their class
        [2, 3]
    """
    s = np.asarray(scores, float)
    dropped = np.zeros(len(s), bool)
    if rate <= 0 or not len(s):
        return dropped
    if balance == "median":
        s = center_per_group(torch.from_numpy(s), groups=torch.from_numpy(np.asarray(cls)), min_count=1).double().numpy()
    groups = [cls == c for c in np.unique(cls)] if balance == "class" else [np.ones(len(s), bool)]
    for m in groups:
        if (~np.isnan(s[m])).any():
            dropped[m] = s[m] > np.nanquantile(s[m], 1 - rate)
    return dropped


def suggested_fix(label: torch.Tensor, match: dict, margin: float, floor: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The review's suggested box: the label moved by the ``agree`` gate (full strength) toward the mean of both
    models' detections; the label itself (weight 0) unless both models detect its class here.

    Args:
        label (torch.Tensor): (1, 4) xyxy.
        match (dict): ``{"f": (1, 4), "g": (1, 4)}``, each model's best-overlapping detection of the labelled class;
            a model without one is left out.
        margin (float): ``agree_margin``.
        floor (float): ``agree_floor``.

    Returns:
        fix (torch.Tensor): (1, 4) xyxy; weight (torch.Tensor): (1,) in [0, 1].
    """
    if len(match) < 2:
        return label, torch.zeros(1)
    w, _ = agreement_weights(label, match["f"], match["g"], 1.0, margin, floor=floor)
    return blend(label, (match["f"] + match["g"]) / 2, w), w


def rebox_suggestion(label: torch.Tensor, match: dict, conf: dict, min_conf: float) -> torch.Tensor | None:
    """The box ``--rebox-conf`` would keep the label on if it were dropped (``correction.rebox_dropped``), or None.

    Args:
        label (torch.Tensor): (1, 4) xyxy.
        match (dict): ``{"f": (1, 4), "g": (1, 4)}``, each model's best-overlapping detection of the labelled class.
        conf (dict): Each model's confidence of that detection.
        min_conf (float): The confidence both need.

    Examples:
        >>> t, b = torch.tensor([[0.0, 0, 10, 10]]), torch.tensor([[1.0, 1, 9, 9]])
        >>> rebox_suggestion(t, {"f": b, "g": b}, {"f": 0.9, "g": 0.6}, 0.5).tolist()
        [[1.0, 1.0, 9.0, 9.0]]
        >>> rebox_suggestion(t, {"f": b}, {"f": 0.9}, 0.5) is None  # g has no detection of the labelled class
        True
    """
    if len(match) < 2:
        return None
    box, ok = rebox_dropped(label, torch.ones(1, dtype=torch.bool), match["f"], torch.tensor([float(conf["f"])]),
                            match["g"], torch.tensor([float(conf["g"])]), min_conf)
    return box if bool(ok[0]) else None


def image_key(im_file: str, root: Path) -> str:
    """An image as the review names it: relative to the dataset root (its ``path``), or as given without one."""
    return os.path.relpath(im_file, root) if root.is_dir() else im_file


@global_rng_kept()  # mid-run (refine_every) too: the train augmentation stream stays as it was
def build_review(trainer, out: Path | None = None, conf: float = 0.5) -> Path:
    """Score every train box with both EMA models and write ``review.csv`` (see the module docstring)."""
    import torchvision
    from ultralytics.utils.nms import non_max_suppression

    from .criterion import object_scores

    pair = trainer.ema.ema
    crit = trainer.model.criterion if hasattr(trainer.model, "criterion") else None
    if crit is None or crit.loss_g is None:
        raise ValueError("the review queue needs a co-teaching pair (not mode none/soft)")
    root = Path(trainer.data.get("path") or ".")
    from .compat import unwrap_model

    loader = train_split_loader(trainer)
    models = {"f": pair.model_f, "g": pair.model_g}

    judges = getattr(unwrap_model(trainer.model), "judges", None) if crit.cfg.select_judges != "none" else None
    memory = trainer_memory(trainer)
    recs = []
    for batch in loader:
        batch = trainer.preprocess_batch(batch)
        img = batch["img"]
        hw = img.shape[2:]
        preds = {r: m(img) for r, m in models.items()}
        dec = {r: crit.loss_f.decode(preds[r]) for r in models}
        scores = {}
        for me, peer in (("f", "g"), ("g", "f")):
            a = crit.loss_f.assign(dec[me], batch)
            terms = crit.loss_f.selection_terms(dec[peer], a, batch, crit.cfg.select_signal)
            s, has = object_scores(terms, a, crit.cfg)
            scores[me] = torch.where(has, s, torch.full_like(s, float("nan"))).cpu()
            if judges is not None:  # the peer's frozen judge on the same boxes
                j = judges[0 if peer == "f" else 1]
                terms = crit.loss_f.selection_terms(crit.loss_f.decode(j(img)), a, batch, crit.cfg.select_signal)
                s, has = object_scores(terms, a, crit.cfg)
                scores[f"judge_{me}"] = torch.where(has, s, torch.full_like(s, float("nan"))).cpu()
        dets = {r: non_max_suppression(preds[r], conf_thres=0.05, iou_thres=0.6, nc=len(trainer.data["names"]))
                for r in models}
        bidx = batch["batch_idx"].long().cpu()
        wh = torch.tensor([hw[1], hw[0], hw[1], hw[0]], dtype=torch.float32)
        for b in range(img.shape[0]):
            im_file = batch["im_file"][b]
            rel = image_key(im_file, root)
            ori, rp = batch["ori_shape"][b], batch["ratio_pad"][b]
            rows = (bidx == b).nonzero().view(-1)
            lab = xywh2xyxy(batch["bboxes"][rows].float().cpu()) * wh  # letterboxed pixels
            cls = batch["cls"][rows].view(-1).long().cpu()
            d = {r: dets[r][b].float().cpu() for r in models}  # (n, 6) xyxy conf cls
            lab_n = xyxy2xywh(letterbox_to_original(lab, hw, ori, rp)) if len(lab) else lab
            mem = ({r: remembered_scores(*memory[0][r], memory[1], im_file, len(rows)) for r in ("f", "g")}
                   if memory is not None else None)
            for j in range(len(rows)):
                rec = {"kind": "label", "image": rel, "box": j, "cls": int(cls[j]),
                       **dict(zip(("cx", "cy", "w", "h"), lab_n[j].tolist())),
                       "score_f": float(scores["f"][rows[j]]), "score_g": float(scores["g"][rows[j]]),
                       **{k: float(scores[k][rows[j]]) for k in ("judge_f", "judge_g") if k in scores},
                       **({f"memory_{r}": float(mem[r][j]) for r in ("f", "g")} if mem is not None else {})}
                best_box, match = None, {}
                for r in ("f", "g"):
                    if len(d[r]):
                        iou = torchvision.ops.box_iou(lab[j:j + 1], d[r][:, :4])[0]
                        k = int(iou.argmax())
                        rec.update({f"det_cls_{r}": int(d[r][k, 5]), f"det_conf_{r}": float(d[r][k, 4]),
                                    f"det_iou_{r}": float(iou[k])})
                        if int(d[r][k, 5]) == int(cls[j]):
                            match[r] = d[r][k:k + 1, :4]
                        if best_box is None or float(d[r][k, 4]) > best_box[0]:
                            best_box = (float(d[r][k, 4]), d[r][k:k + 1, :4])
                if len(match) == 2:  # how well the two models agree with each other on the labelled class
                    rec["det_iou_fg"] = float(torchvision.ops.box_iou(match["f"], match["g"])[0, 0])
                if best_box is not None:
                    bx = xyxy2xywh(letterbox_to_original(best_box[1], hw, ori, rp))[0].tolist()
                    rec.update(dict(zip(("det_cx", "det_cy", "det_w", "det_h"), bx)))
                rb = rebox_suggestion(lab[j:j + 1], match, {r: rec[f"det_conf_{r}"] for r in match},
                                      crit.cfg.rebox_conf or 0.5)
                if rb is not None:
                    bx = xyxy2xywh(letterbox_to_original(rb, hw, ori, rp))[0].tolist()
                    rec.update(dict(zip(("rebox_cx", "rebox_cy", "rebox_w", "rebox_h"), bx)))
                fix, wt = suggested_fix(lab[j:j + 1], match, crit.cfg.agree_margin, crit.cfg.agree_floor)
                bx = xyxy2xywh(letterbox_to_original(fix, hw, ori, rp))[0].tolist()
                rec.update({**dict(zip(("fix_cx", "fix_cy", "fix_w", "fix_h"), bx)), "fix_weight": float(wt[0])})
                recs.append(rec)
            # confident unlabelled detections: both models agree on an object no label covers
            df, dg = d["f"][d["f"][:, 4] >= conf], d["g"][d["g"][:, 4] >= conf]
            if len(df) and len(dg):
                iou_fg = torchvision.ops.box_iou(df[:, :4], dg[:, :4])
                iou_fg[df[:, 5:6] != dg[:, 5].view(1, -1)] = 0.0  # same class only
                best = iou_fg.max(1)
                for k in (best.values >= 0.5).nonzero().view(-1).tolist():
                    if len(lab) and float(torchvision.ops.box_iou(df[k:k + 1, :4], lab).max()) >= 0.3:
                        continue
                    gk = int(best.indices[k])
                    bx = xyxy2xywh(letterbox_to_original(df[k:k + 1, :4], hw, ori, rp))[0].tolist()
                    recs.append({"kind": "unlabelled", "image": rel, "box": -1, "cls": int(df[k, 5]),
                                 **dict(zip(("cx", "cy", "w", "h"), bx)),
                                 "det_cls_f": int(df[k, 5]), "det_conf_f": float(df[k, 4]),
                                 "det_cls_g": int(dg[gk, 5]), "det_conf_g": float(dg[gk, 4]),
                                 "suspect": (float(df[k, 4]) + float(dg[gk, 4])) / 2})
    labels = [r for r in recs if r["kind"] == "label"]
    rate = float(crit.rate)
    cls = np.array([r["cls"] for r in labels])
    edges = getattr(crit, "size_edges", None)
    if edges is not None and crit.cfg.size_strata > 1 and labels:  # grouped as the selection groups them
        cls = strata_groups(torch.from_numpy(cls), torch.tensor([[r["w"], r["h"]] for r in labels]), edges).numpy()
    balance = crit.cfg.select_balance
    if memory is not None and labels:  # the selection ranks the running means (class-centred under median)
        for role in ("f", "g"):
            for r in labels:
                r[f"score_{role}"] = r[f"memory_{role}"]
        balance = "none" if balance == "median" else balance
    if judges is not None and labels:  # as the judged selection ranks them
        for role in ("f", "g"):
            s, b = judged_scores(np.array([r[f"score_{role}"] for r in labels], float),
                                 np.array([r[f"judge_{role}"] for r in labels], float), cls, balance)
            for r, v in zip(labels, s):
                r[f"score_{role}"] = float(v)
        balance = b
    dropped = {role: drop_verdicts(np.array([r[f"score_{role}"] for r in labels], float), cls, rate, balance)
               for role in ("f", "g")}
    scales = getattr(crit, "class_scales", None)
    if scales is not None and labels:  # class_rates: each class keeps its share of its drops, as in training
        true_cls = torch.tensor([int(r["cls"]) for r in labels])
        for role in ("f", "g"):
            s = torch.tensor([r[f"score_{role}"] for r in labels], dtype=torch.float64)
            keep = scale_drops(torch.from_numpy(~dropped[role]), s, ~s.isnan(), true_cls, scales.cpu())
            dropped[role] = ~keep.numpy()
    if crit.cfg.drop_rule == "both" and crit.cfg.coteach_mode == "per-object":  # dropped only where both rankings drop
        dropped["f"] = dropped["g"] = dropped["f"] & dropped["g"]
    for role in ("f", "g"):
        for r, v in zip(labels, dropped[role]):
            r[f"dropped_{role}"] = bool(v)
    if labels:
        col = {k: np.array([r.get(k, np.nan) for r in labels], float) for k in
               ("score_f", "score_g", "cls", "det_cls_f", "det_conf_f", "det_iou_f", "det_cls_g", "det_conf_g",
                "det_iou_g")}
        rk = label_suspicion(*col.values())
        for r, v in zip(labels, rk):
            r["suspect"] = float(v)
    recs.sort(key=lambda r: -r.get("suspect", 0.0))
    out = Path(out or trainer.save_dir / "review.csv")
    tmp = out.with_name(f".{out.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(COLUMNS))
        w.writeheader()
        for r in recs:
            w.writerow({k: (round(v, 5) if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(tmp, out)
    return out


def contact_sheet(csv_path: str | Path, root: str | Path, out: str | Path, top: int = 48, tile: int = 160,
                  names: dict | None = None) -> Path:
    """Draw the ``top`` rows of a review queue as image crops (label in red, the pair's best detection in green)."""
    import cv2
    import pandas as pd

    df = pd.read_csv(csv_path).head(top)
    root = Path(root)
    tiles = []
    for _, r in df.iterrows():
        im = cv2.imread(str(root / r["image"]))
        if im is None:
            continue
        h, w = im.shape[:2]

        def xyxy(cx, cy, bw, bh):
            return int((cx - bw / 2) * w), int((cy - bh / 2) * h), int((cx + bw / 2) * w), int((cy + bh / 2) * h)

        x1, y1, x2, y2 = xyxy(r["cx"], r["cy"], r["w"], r["h"])
        cv2.rectangle(im, (x1, y1), (x2, y2), (0, 0, 255), 1)
        if not pd.isna(r.get("det_cx")):
            d = xyxy(r["det_cx"], r["det_cy"], r["det_w"], r["det_h"])
            cv2.rectangle(im, d[:2], d[2:], (0, 200, 0), 1)
        m = max(x2 - x1, y2 - y1)  # a crop around the box, twice its size
        cx, cy = (x1 + x2) // 2, (y1 + y2) // 2
        crop = im[max(0, cy - m): cy + m, max(0, cx - m): cx + m]
        crop = cv2.resize(crop if crop.size else im, (tile, tile))
        name = (names or {}).get(int(r["cls"]), str(int(r["cls"])))
        cv2.putText(crop, f"{r['kind'][:5]} {name} {r['suspect']:.2f}", (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (255, 255, 255), 1)
        tiles.append(crop)
    if not tiles:
        raise ValueError(f"no readable images for the rows of {csv_path} under {root}")
    cols = min(8, len(tiles))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    sheet = np.vstack([np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)])
    out = Path(out)
    tmp = out.with_name(f".tmp{os.getpid()}{out.suffix}")
    cv2.imwrite(str(tmp), sheet)
    os.replace(tmp, out)
    return out


def get_args_parser() -> argparse.ArgumentParser:
    """Arguments of ``python -m yolov5_coteach.review``."""
    p = argparse.ArgumentParser(description="Render the worst rows of a review queue as a contact sheet.")
    p.add_argument("csv", help="review.csv of a run")
    p.add_argument("--root", default=None, help="dataset root the image paths are relative to (default: from the "
                                                "run's args.yaml)")
    p.add_argument("--top", type=int, default=48)
    p.add_argument("--out", default=None, help="output image (default: review.jpg next to the csv)")
    return p


def main(args: argparse.Namespace) -> Path:
    """Render the sheet and print its path."""
    import yaml

    csv_path = Path(args.csv)
    root, names = args.root, None
    if root is None:
        run_args = csv_path.parent / "args.yaml"
        if not run_args.is_file():
            raise SystemExit(f"--root is needed: {run_args} not found")
        from ultralytics.data.utils import check_det_dataset

        data = check_det_dataset(yaml.safe_load(run_args.read_text())["data"])
        root, names = data["path"], data["names"]
    out = contact_sheet(csv_path, root, args.out or csv_path.with_name("review.jpg"), args.top, names=names)
    print(out)
    return out


if __name__ == "__main__":
    from .console import run

    run(main, get_args_parser().parse_args())
