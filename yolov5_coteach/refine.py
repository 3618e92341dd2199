"""Label refinement (issue 12): a new train label set written from a pair's review queue, to train a second round on.

Co-teaching decides, box by box, what each model learns from *in this run*; it never changes the labels. At the end
of a run the pair has an opinion on every train box (``review.csv``, :mod:`yolov5_coteach.review`), and the same
opinion can be written back as labels: the classic "refine the pseudo labels, train again" round of self-training,
with the two models' *agreement* standing in for one teacher's confidence. Each rule is one field of
:class:`RefineConfig`, and ``None`` / ``False`` turns it off:

- **class** (``class_conf``): where both models' best-overlapping detection (IoU ≥ ``match_iou`` with the box) names
  the same other class at ≥ ``class_conf`` each, the box takes that class;
- **box** (``rebox``), one of two rules (``rebox_to``, ``detection`` by default since session 38: on every profile
  measured it leaves cleaner labels, and on the mix a second round on them beat the ``fix`` rule's on 3 of 3 seeds):
  ``fix``: the box becomes the review's suggested fix (``fix_*``: the ``agree`` gate of box correction at full
  strength, moved toward the mean of both models' detections of its class; the box itself where they do not agree
  away from it); with ``rebox_conf``, only where both of those detections are at least that confident;
  ``detection``: the box becomes the pair's detection (``det_*``, the more confident of the two models'
  best-overlapping detections) where both models detect its class there at ≥ ``rebox_conf`` (0.1 when unset) and
  the label overlaps both detections by at least ``rebox_iou[0]`` (the same object) but not by ``rebox_iou[1]``
  (a box the pair sees differently). A label the pair's boxes already agree with stays exactly as it is, so good
  labels are hardly touched, while the ``agree`` gate moves about 40 % of the clean labels a little. With
  ``rebox_full``, the box moves only part of the way, edge by edge: a fraction ``min(1, c / rebox_full)`` of it,
  ``c`` the less confident model's confidence, so a detection both models are barely sure of moves a box a little.
  With ``rebox_blend`` (0.8 by default since session 42; 1 moves a box all the way) every moved box goes that
  fraction of the way, edge by edge (times the ``rebox_full`` fraction): the label and the detection are two noisy
  readings of one object, and a blend of both errs less than either. On all-loose and on clean labels the blend
  leaves cleaner labels than the whole move at every review scored, and with it ``--refine-every 5`` closes 45 % of
  the all-loose gap in 25 epochs (3 seeds) against 32 % (benchmarks/README.md, "Moving a box most of the way").
  With ``rebox_debias`` (the default since session 40) the detection's width and height are first divided by the
  pair's size offset for the class: the geometric mean of ``det_w / w`` (and of ``det_h / h``) over every label of
  the class that both models detect as that class at the rule's gates (at least ``DEBIAS_MIN`` labels; else no
  offset). Random label noise (a loose edge moved either way) averages out over a class, a detector's bias does not:
  the pair trained on loose boxes may draw every sign 12 % too large, and a box moved onto that would teach the bias
  to the next epochs. The offset keeps the labels' mean size per class and the pair's object-by-object extent.
  ``rebox_gate`` decides which labels the box rule may move at all: ``none`` (any it takes), ``box`` (only where
  the two models' detections agree with each other better than either agrees with the label: ``det_iou_fg`` above
  both ``det_iou_*``) or ``class`` (only the classes where that holds for most labels: the median of the gap over
  the labels both models detect as their class is above 0). Where labels are good, the pair's two detections differ
  from each other at least as much as from the label, so a class whose median gap is at or below 0 is left alone.
  ``spread`` moves a label only where its IoU with the pair is under the 10th percentile of the two models' IoU
  with each other over the class (``gate_floors``): the pair's own spread per class is the yardstick of a label
  worth moving. ``persist`` moves a label only where the rule, ungated, would also have moved it at the review
  before (``moved_before``, :func:`rebox_candidates` of that review): a loose label is off the same way at every
  review, while the good labels the pair draws badly change from review to review (session 49, on the mix: of the
  boxes moved at two reviews in a row 93-100 % of the cars and signs moved closer to their clean box, of the others
  33-84 %; on clean labels 3-5 of the 31-38 moved after epoch 17 were moved after epoch 12 too). Trained, it is
  opt-in: on all-loose labels the moves it holds back were as good as the ones it keeps. With ``rebox_recall`` (any
  gate) a class's labels move only where the pair finds at least that share of them (``known_classes``): a class
  the pair has not learned yet keeps its labels;
- **add** (``add_conf``): a confident unlabelled detection of the review (both models, the same class, IoU ≥ 0.5
  between them, no label at IoU ≥ 0.3) whose mean confidence is ≥ ``add_conf`` becomes a label;
- **remove** (``remove_conf``): a box that *both* models' selections drop and that neither model detects at
  ≥ ``remove_conf`` (any class, IoU ≥ ``match_iou``) is removed.

Nothing here reads clean labels or the noise sidecar: only the review, which is the pair's own output.

    python -m yolov5_coteach.refine runs/coteach/exp/review.csv --out refined/   # then train on refined/data.yaml

The output is laid out as ``label_owlv2.py`` writes a dataset: ``images/train`` links to the source images,
``labels/train`` the refined labels, ``images/{val,test}`` linked with their own labels copied (evaluation stays on
the original ground truth), ``data.yaml`` and ``refine.json`` (settings, counts and the size offsets taken out per
class). Files are written atomically. Refining again into the same ``--out`` replaces the set: files the earlier
refine wrote and this one does not are removed. An ``--out`` that is not empty and holds no ``refine.json`` is
refused.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .config import REFINE_ADD_CONF, REFINE_GATES
from .noise import write_text_atomic

RULES = ("reclassed", "reboxed", "added", "removed")
DEBIAS_MIN = 10  # labels of a class the pair must detect before its size offset is used (rebox_debias)
REBOX_TO = ("fix", "detection")
REBOX_GATES = REFINE_GATES  # one list: the coteach key refine_gate is this rebox_gate
SPREAD_QUANTILE = 0.1  # rebox_gate="spread": the quantile of the pair's own IoUs (det_iou_fg) a label must fall under
ANY_IOU = 1.01  # a floor no IoU reaches: the gate lets any label of the class move


@dataclass(frozen=True)
class RefineConfig:
    """Which refinement rules run, and their gates (see the module docstring)."""

    class_conf: float | None = 0.5
    rebox: bool = True
    rebox_conf: float | None = None
    rebox_to: str = "detection"
    rebox_iou: tuple[float, float] = (0.3, 0.7)
    rebox_full: float | None = None
    rebox_debias: bool = True
    rebox_blend: float = 0.8
    rebox_gate: str = "none"
    rebox_recall: float | None = None
    add_conf: float | None = REFINE_ADD_CONF
    remove_conf: float | None = None
    match_iou: float = 0.5

    def __post_init__(self):
        """Gates are confidences / IoUs in (0, 1]."""
        for k in ("class_conf", "rebox_conf", "rebox_full", "rebox_blend", "rebox_recall", "add_conf", "remove_conf",
                  "match_iou"):
            v = getattr(self, k)
            if v is not None and not 0.0 < float(v) <= 1.0:
                raise ValueError(f"refine: {k} must be in (0, 1] or None, got {v}")
        if self.rebox_gate not in REBOX_GATES:
            raise ValueError(f"refine: rebox_gate must be one of {REBOX_GATES}, got {self.rebox_gate!r}")
        if self.rebox_to not in REBOX_TO:
            raise ValueError(f"refine: rebox_to must be one of {REBOX_TO}, got {self.rebox_to!r}")
        lo, hi = (float(v) for v in self.rebox_iou)
        if not 0.0 <= lo < hi <= 1.0:
            raise ValueError(f"refine: rebox_iou must be (low, high) with 0 <= low < high <= 1, got {self.rebox_iou}")


def _num(v) -> float:
    """A review cell as a float; empty cells (no detection) are 0."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return 0.0
    return 0.0 if np.isnan(f) else f


def _flag(v) -> bool:
    """``dropped_*`` cells as written by csv (``True`` / ``False``) or read back by pandas."""
    return str(v).strip().lower() in ("true", "1", "1.0")


def refine_box(row: dict, cfg: RefineConfig, offsets: dict | None = None, floors: dict | None = None,
               moved_before: set | None = None) -> tuple[list | None, tuple[str, ...]]:
    """The refined label of one review ``label`` row: ``[cls, cx, cy, w, h]`` or None (removed), and the rules applied.

    Examples:
        >>> r = {"cls": 1, "cx": .5, "cy": .5, "w": .2, "h": .2, "dropped_f": False, "dropped_g": False,
        ...      "det_cls_f": 0, "det_conf_f": .9, "det_iou_f": .8, "det_cls_g": 0, "det_conf_g": .7, "det_iou_g": .8,
        ...      "fix_cx": .5, "fix_cy": .5, "fix_w": .1, "fix_h": .1, "fix_weight": 1.0}
        >>> refine_box(r, RefineConfig(rebox_to="fix"))  # both name class 0 at >= 0.5: relabelled, moved to the fix
        ([0, 0.5, 0.5, 0.1, 0.1], ('reclassed', 'reboxed'))
        >>> refine_box({**r, "det_conf_g": .4}, RefineConfig(rebox=False))  # g is not sure: the label stays
        ([1, 0.5, 0.5, 0.2, 0.2], ())
        >>> refine_box({**r, "cls": 0}, RefineConfig(rebox_to="fix", rebox_conf=0.8))  # g at 0.7 only: the box stays
        ([0, 0.5, 0.5, 0.2, 0.2], ())
        >>> refine_box({**r, "dropped_f": True, "dropped_g": True, "det_conf_f": .05, "det_conf_g": .02},
        ...            RefineConfig(remove_conf=0.1))
        (None, ('removed',))
    """
    c = int(row["cls"])
    box = [float(row[k]) for k in ("cx", "cy", "w", "h")]
    seen = {r: _num(row.get(f"det_conf_{r}")) if _num(row.get(f"det_iou_{r}")) >= cfg.match_iou else 0.0
            for r in ("f", "g")}
    if (cfg.remove_conf is not None and _flag(row.get("dropped_f")) and _flag(row.get("dropped_g"))
            and max(seen.values()) < cfg.remove_conf):
        return None, ("removed",)
    done = []
    if cfg.class_conf is not None:
        cf, cg = row.get("det_cls_f"), row.get("det_cls_g")
        if (_num(row.get("det_iou_f")) > 0 and _num(row.get("det_iou_g")) > 0 and int(_num(cf)) == int(_num(cg))
                and int(_num(cf)) != c and min(seen.values()) >= cfg.class_conf):
            c = int(_num(cf))
            done.append("reclassed")
    if cfg.rebox and may_move(row, cfg, floors, moved_before):
        fix = detection_rebox(row, cfg, offsets) if cfg.rebox_to == "detection" else agree_rebox(row, cfg)
        if fix is not None and fix[2] > 0 and fix[3] > 0:
            box = fix
            done.append("reboxed")
    return [c, *box], tuple(done)


def self_agreement(row: dict) -> float:
    """How much better the pair agrees with itself on a label than with the label: ``det_iou_fg`` (the IoU of the two
    models' detections of the labelled class with each other) minus the larger of their IoUs with the label; NaN where
    the two do not both detect the labelled class there.

    Examples:
        >>> round(self_agreement({"det_iou_f": .6, "det_iou_g": .55, "det_iou_fg": .9}), 3)  # they agree: a loose box
        0.3
        >>> round(self_agreement({"det_iou_f": .6, "det_iou_g": .55, "det_iou_fg": .4}), 3)  # each errs its own way
        -0.2
        >>> self_agreement({"det_iou_f": .6, "det_iou_g": .55})
        nan
    """
    fg = row.get("det_iou_fg")
    fg = float("nan") if fg is None or fg == "" else float(fg)
    return fg - max(_num(row.get("det_iou_f")), _num(row.get("det_iou_g")))


def gate_floors(rows: list[dict], cfg: RefineConfig) -> dict[int, float] | None:
    """Per class, the IoU with the pair under which ``rebox_gate`` lets the box rule move a label (``may_move``),
    over the labels both models detect as their class (the detection rule's gates, any IoU from ``rebox_iou[0]``
    up) that have a ``det_iou_fg``; a class with fewer than ``DEBIAS_MIN`` such labels is left out (nothing of it
    moves). None under ``none`` and ``box`` (no per-class state) unless ``rebox_recall`` is set: then every class the
    pair has not learned (``known_classes``) gets 0.0 (none of it moves), and under ``none`` / ``box`` the others
    ``ANY_IOU`` (any label the rule takes).

    - ``class``: 1.0 (any label the rule takes) for the classes where the median of ``self_agreement`` is above 0,
      the pair agreeing with itself better than with most labels; 0.0 (none) for the others;
    - ``spread``: the ``SPREAD_QUANTILE`` quantile of ``det_iou_fg``, the pair's own spread: a label moves only where
      it disagrees with the pair more than the two models disagree with each other on 90 % of the class's objects.

    Examples:
        >>> row = {"cls": 0, "det_cls_f": 0, "det_conf_f": .5, "det_iou_f": .6, "det_cls_g": 0, "det_conf_g": .5,
        ...        "det_iou_g": .6, "det_iou_fg": .9}
        >>> rows = [row] * 6 + [{**row, "cls": 1, "det_cls_f": 1, "det_cls_g": 1, "det_iou_fg": .5}] * 12
        >>> gate_floors(rows + [{**row, "det_iou_fg": .5}] * 5, RefineConfig(rebox_gate="class"))  # 0: 6 of 11
        {0: 1.0, 1: 0.0}
        >>> gate_floors(rows, RefineConfig(rebox_gate="class"))  # class 0 has only 6 such labels
        {1: 0.0}
        >>> fg = [{**row, "det_iou_fg": v / 20} for v in range(1, 21)]  # 0.05 ... 1.0
        >>> {c: round(v, 3) for c, v in gate_floors(fg, RefineConfig(rebox_gate="spread")).items()}
        {0: 0.145}
    """
    known = known_classes(rows, cfg)
    if cfg.rebox_gate not in ("class", "spread"):
        return None if known is None else {c: ANY_IOU if ok else 0.0 for c, ok in known.items()}
    seen: dict[int, list] = {}
    for row in rows:
        g = self_agreement(row)
        if not np.isnan(g) and _detects_its_class(row, cfg):
            seen.setdefault(int(row["cls"]), []).append((g, _num(row.get("det_iou_fg"))))
    seen = {c: np.array(v) for c, v in sorted(seen.items()) if len(v) >= DEBIAS_MIN}
    if cfg.rebox_gate == "class":
        floors = {c: 1.0 if float(np.median(v[:, 0])) > 0 else 0.0 for c, v in seen.items()}
    else:
        floors = {c: float(np.quantile(v[:, 1], SPREAD_QUANTILE)) for c, v in seen.items()}
    return floors if known is None else {c: v if known.get(c) else 0.0 for c, v in floors.items()}


def known_classes(rows: list[dict], cfg: RefineConfig) -> dict[int, bool] | None:
    """``rebox_recall``: per class, whether the pair finds at least that share of the class's labels (both models
    detect the class on the label at the detection rule's gates, ``_detects_its_class``); None when unset.

    A pair that finds a quarter of a class's labels has not learned the class, and its boxes of the few it finds are
    no better than the labels: on the demo's mix the pair finds 0 %, 2 % and 23 % of the persons at its three
    reviews (cars and signs 54–72 %), and the persons it moves go from IoU 0.81 with their clean box to 0.66.

    Examples:
        >>> row = {"cls": 0, "det_cls_f": 0, "det_conf_f": .5, "det_iou_f": .6, "det_cls_g": 0, "det_conf_g": .5,
        ...        "det_iou_g": .6}
        >>> rows = [row] * 3 + [{**row, "det_conf_g": .0}] + [{**row, "cls": 1, "det_cls_f": 1, "det_cls_g": 1}]
        >>> rows += [{**row, "cls": 1, "det_iou_f": .0}] * 3  # class 1: 1 of 4 labels found
        >>> known_classes(rows, RefineConfig(rebox_recall=0.5))  # class 0: 3 of 4
        {0: True, 1: False}
        >>> known_classes(rows, RefineConfig()) is None
        True
    """
    if cfg.rebox_recall is None:
        return None
    count: dict[int, list] = {}
    for row in rows:
        n = count.setdefault(int(row["cls"]), [0, 0])
        n[0] += 1
        n[1] += _detects_its_class(row, cfg)
    return {c: found >= float(cfg.rebox_recall) * n for c, (n, found) in sorted(count.items())}


def may_move(row: dict, cfg: RefineConfig, floors: dict | None = None, moved_before: set | None = None) -> bool:
    """Whether ``rebox_gate`` lets the box rule move this label: always under ``none``; under ``box`` where the two
    models agree with each other better than with the label (``self_agreement`` > 0); under ``class`` and
    ``spread`` where the label's larger IoU with the two detections is under its class's floor (``gate_floors``);
    with ``rebox_recall``, in any case only in a class the pair has learned (its floor is 0.0 otherwise); under
    ``persist`` only a label in ``moved_before`` (its ``(image, box)``)."""
    if cfg.rebox_gate == "box" and not self_agreement(row) > 0:
        return False
    if cfg.rebox_gate == "persist" and (row["image"], int(row["box"])) not in (moved_before or set()):
        return False
    if cfg.rebox_gate in ("class", "spread") or cfg.rebox_recall is not None:
        c = int(row["cls"])
        return bool(floors) and c in floors and max(_num(row.get("det_iou_f")), _num(row.get("det_iou_g"))) < floors[c]
    return True


def agree_rebox(row: dict, cfg: RefineConfig) -> list | None:
    """``rebox_to="fix"``: the review's suggested fix, or None where the ``agree`` gate moves nothing."""
    sure = cfg.rebox_conf is None or all(
        int(_num(row.get(f"det_cls_{r}"))) == int(row["cls"]) and _num(row.get(f"det_conf_{r}")) >= cfg.rebox_conf
        for r in ("f", "g"))
    if not sure or _num(row.get("fix_weight")) <= 0:
        return None
    return [_num(row.get(k)) for k in ("fix_cx", "fix_cy", "fix_w", "fix_h")]


def detection_rebox(row: dict, cfg: RefineConfig, offsets: dict | None = None) -> list | None:
    """``rebox_to="detection"``: the pair's detection where both models see the labelled object with another extent.

    Examples:
        >>> r = {"cls": 0, "cx": .5, "cy": .5, "w": .2, "h": .2,  # the label: edges .4 .4 .6 .6
        ...      "det_cls_f": 0, "det_conf_f": .3, "det_iou_f": .55, "det_cls_g": 0, "det_conf_g": .2, "det_iou_g": .6,
        ...      "det_cx": .5, "det_cy": .5, "det_w": .1, "det_h": .2}  # the detection's: .45 .4 .55 .6
        >>> detection_rebox(r, RefineConfig(rebox_blend=1.0))  # all the way
        [0.5, 0.5, 0.1, 0.2]
        >>> detection_rebox(r, RefineConfig())  # the default: 80 % of the way, edge by edge (x: .44 / .56)
        [0.5, 0.5, 0.12, 0.2]
        >>> detection_rebox({**r, "det_iou_f": .8, "det_iou_g": .9}, RefineConfig()) is None
        True
        >>> detection_rebox({**r, "det_cls_g": 1}, RefineConfig()) is None  # g names another class
        True
        >>> detection_rebox({**r, "det_conf_g": .05}, RefineConfig()) is None  # g is not sure
        True
        >>> detection_rebox(r, RefineConfig(rebox_full=0.5, rebox_blend=1.0))  # g at 0.2: 0.2 / 0.5 = 40 % of the way
        [0.5, 0.5, 0.16, 0.2]
        >>> detection_rebox(r, RefineConfig(rebox_blend=1.0), {0: (1.25, 0.8)})  # its offset: 25 % wide, 20 % short
        [0.5, 0.5, 0.08, 0.25]
    """
    c, lo, hi = int(row["cls"]), float(cfg.rebox_iou[0]), float(cfg.rebox_iou[1])
    if not _detects_its_class(row, cfg, hi):
        return None
    det = [_num(row.get(k)) for k in ("det_cx", "det_cy", "det_w", "det_h")]
    if cfg.rebox_debias and offsets and c in offsets:
        det[2], det[3] = det[2] / offsets[c][0], det[3] / offsets[c][1]
    t = float(cfg.rebox_blend)
    if cfg.rebox_full is not None:
        t *= min(1.0, min(_num(row.get("det_conf_f")), _num(row.get("det_conf_g"))) / cfg.rebox_full)
    if t >= 1.0:
        return det
    a, b = (_edges(v) for v in ([_num(row.get(k)) for k in ("cx", "cy", "w", "h")], det))
    x1, y1, x2, y2 = (p + t * (q - p) for p, q in zip(a, b))
    return [round((x1 + x2) / 2, 6), round((y1 + y2) / 2, 6), round(x2 - x1, 6), round(y2 - y1, 6)]


def _detects_its_class(row: dict, cfg: RefineConfig, below: float = 1.01) -> bool:
    """Both models detect the label's class on it at the detection rule's gates (confidence ≥ ``rebox_conf``, 0.1
    when unset; IoU with the label ≥ ``rebox_iou[0]`` and under ``below``). An empty cell reads as confidence 0."""
    c, lo = int(row["cls"]), float(cfg.rebox_iou[0])
    conf = 0.1 if cfg.rebox_conf is None else cfg.rebox_conf
    return all(int(_num(row.get(f"det_cls_{r}"))) == c and _num(row.get(f"det_conf_{r}")) >= conf
               and lo <= _num(row.get(f"det_iou_{r}")) < below for r in ("f", "g"))


def size_offsets(rows: list[dict], cfg: RefineConfig = RefineConfig()) -> dict[int, tuple[float, float]]:
    """The pair's size offset per class (``rebox_debias``): the geometric means of ``det_w / w`` and ``det_h / h``
    over the label rows whose class both models detect on them (the rule's gates, any IoU from ``rebox_iou[0]``
    up: the labels the pair agrees with count too); a class with fewer than ``DEBIAS_MIN`` such labels has none.

    Examples:
        >>> row = {"cls": 0, "w": .1, "h": .2, "det_w": .2, "det_h": .2, "det_cls_f": 0, "det_conf_f": .5,
        ...        "det_iou_f": .5, "det_cls_g": 0, "det_conf_g": .5, "det_iou_g": .5}
        >>> rows = [row] * 5 + [{**row, "det_w": .05}] * 5  # widths twice and half the label's: no offset in w
        >>> {c: tuple(round(v, 3) for v in o) for c, o in size_offsets(rows).items()}
        {0: (1.0, 1.0)}
        >>> size_offsets(rows[:9])  # nine labels: too few
        {}
    """
    logs: dict[int, list] = {}
    for row in rows:
        w, h, dw, dh = (_num(row.get(k)) for k in ("w", "h", "det_w", "det_h"))
        if min(w, h, dw, dh) > 0 and _detects_its_class(row, cfg):
            logs.setdefault(int(row["cls"]), []).append((np.log(dw / w), np.log(dh / h)))
    return {c: tuple(float(np.exp(v)) for v in np.mean(x, axis=0)) for c, x in sorted(logs.items())
            if len(x) >= DEBIAS_MIN}


def _label_rows(review) -> list[dict]:
    """The review's ``label`` rows as records, in label-file order."""
    return review[review["kind"] == "label"].sort_values(["image", "box"], kind="stable").to_dict("records")


def _offsets_of(rows: list[dict], cfg: RefineConfig) -> dict[int, tuple[float, float]]:
    return size_offsets(rows, cfg) if cfg.rebox and cfg.rebox_to == "detection" and cfg.rebox_debias else {}


def review_size_offsets(review, cfg: RefineConfig = RefineConfig()) -> dict[int, tuple[float, float]]:
    """The size offsets (``size_offsets``) that ``cfg``'s box rule takes out of the boxes it moves, over a review
    queue's labels: ``{}`` where the rule uses none (``rebox_debias`` off, the ``fix`` rule, ``rebox`` off)."""
    return _offsets_of(_label_rows(review), cfg)


def review_gate_floors(review, cfg: RefineConfig = RefineConfig()) -> dict[int, float] | None:
    """``gate_floors`` over a review queue's labels; None where the gate has none (or the box rule is off)."""
    return gate_floors(_label_rows(review), cfg) if cfg.rebox else None


def offsets_by_name(offsets: dict, names: dict) -> dict[str, dict[str, float]]:
    """Size offsets keyed by class name, rounded for ``refine.json`` and the log: ``{name: {"w": .., "h": ..}}``.

    Examples:
        >>> offsets_by_name({0: (1.05261, 0.9), 2: (1.2, 1.19)}, {0: "car", 1: "person", 2: "sign"})
        {'car': {'w': 1.053, 'h': 0.9}, 'sign': {'w': 1.2, 'h': 1.19}}
    """
    return {str(names.get(c, c)): {"w": round(w, 3), "h": round(h, 3)} for c, (w, h) in offsets.items()}


def _edges(b: list) -> tuple:
    """A normalised ``cx cy w h`` as its edges ``x1 y1 x2 y2``."""
    cx, cy, w, h = b
    return cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2


def clip_xywh(box: list) -> list | None:
    """A normalised ``cx cy w h`` clipped to the image; None if nothing of it is left inside.

    Examples:
        >>> clip_xywh([0.95, 0.5, 0.2, 0.2])  # x from 0.85 to 1.05: clipped at 1.0
        [0.925, 0.5, 0.15, 0.2]
        >>> clip_xywh([1.2, 0.5, 0.2, 0.2]) is None
        True
    """
    x1, y1, x2, y2 = _edges(box)
    x1, y1, x2, y2 = max(x1, 0.0), max(y1, 0.0), min(x2, 1.0), min(y2, 1.0)
    if x2 - x1 <= 0 or y2 - y1 <= 0:
        return None
    return [round((x1 + x2) / 2, 6), round((y1 + y2) / 2, 6), round(x2 - x1, 6), round(y2 - y1, 6)]


def refine_review(review, cfg: RefineConfig = RefineConfig()) -> tuple[dict[str, list], dict[str, int]]:
    """Refined labels per image (the review's ``image`` paths) and how many boxes each rule changed.

    Args:
        review (pandas.DataFrame): ``review.csv`` as read by pandas.
        cfg (RefineConfig): The rules.

    Returns:
        labels (dict): ``{image: [[cls, cx, cy, w, h], ...]}`` in the label file's box order, added boxes last; only
            images the review lists (an image with no label and no confident detection is not in the review).
        counts (dict): ``labels_in``, ``labels_out`` and one count per rule (``RULES``).
    """
    labels, _, counts = refine_with_sources(review, cfg)
    return labels, counts


def refine_with_sources(review, cfg: RefineConfig = RefineConfig(), offsets: dict | None = None,
                        floors: dict | None = None, moved_before: set | None = None
                        ) -> tuple[dict[str, list], dict[str, list], dict[str, int]]:
    """``refine_review`` plus, per image, the source of each refined box: the label's row in the image's label file
    (the review's ``box``), or −1 for an added box. A removed (or clipped-away) label leaves no row, so the sources
    are what ties a refined box to its original (the in-run refinement keeps each box's selection memory by it).
    ``offsets`` are the pair's size offsets to take out of a moved box, ``review_size_offsets`` when None (a caller
    that reports them computes them once and passes them in); ``floors`` likewise the gate's per-class floors
    (``review_gate_floors`` when None). ``moved_before``: under ``rebox_gate="persist"``, the labels the previous
    review's rule moved (:func:`rebox_candidates`); required there (an empty set where there was none: nothing moves).

    Examples:
        >>> import pandas as pd
        >>> rv = pd.DataFrame([
        ...     {"kind": "label", "image": "a.jpg", "box": 0, "cls": 0, "cx": .5, "cy": .5, "w": .2, "h": .2},
        ...     {"kind": "label", "image": "a.jpg", "box": 1, "cls": 1, "cx": 1.3, "cy": .5, "w": .2, "h": .2},
        ...     {"kind": "label", "image": "a.jpg", "box": 2, "cls": 2, "cx": .2, "cy": .2, "w": .1, "h": .1},
        ...     {"kind": "unlabelled", "image": "a.jpg", "box": -1, "cls": 1, "cx": .8, "cy": .8, "w": .1, "h": .1,
        ...      "suspect": .7}])
        >>> labels, src, counts = refine_with_sources(rv)  # box 1 lies outside the image: clipped away
        >>> src, [b[0] for b in labels["a.jpg"]], counts["added"]
        ({'a.jpg': [0, 2, -1]}, [0, 2, 1], 1)
    """
    missing = {"kind", "image", "box", "cls", "cx", "cy", "w", "h"} - set(review.columns)
    if missing:
        raise ValueError(f"refine: not a review queue (columns {sorted(missing)} missing)")
    if cfg.rebox and cfg.rebox_gate != "none" and "det_iou_fg" not in review.columns:
        raise ValueError(f"refine: rebox_gate {cfg.rebox_gate!r} needs the review's det_iou_fg column, which review "
                         f"queues written before it was added lack; write the review again or use rebox_gate 'none'")
    if cfg.rebox and cfg.rebox_gate == "persist" and moved_before is None:
        raise ValueError("refine: rebox_gate 'persist' needs the previous review's moves (moved_before, "
                         "rebox_candidates of that review; python -m yolov5_coteach.refine --previous REVIEW)")
    counts = {"labels_in": 0, "labels_out": 0, **dict.fromkeys(RULES, 0)}
    out: dict[str, list] = {}
    src: dict[str, list] = {}
    lab = _label_rows(review)
    if offsets is None:
        offsets = _offsets_of(lab, cfg)
    if floors is None and cfg.rebox:
        floors = gate_floors(lab, cfg)
    for row in lab:
        counts["labels_in"] += 1
        new, done = refine_box(row, cfg, offsets, floors, moved_before)
        for k in done:
            counts[k] += 1
        box = clip_xywh(new[1:]) if new is not None else None
        out.setdefault(row["image"], [])
        src.setdefault(row["image"], [])
        if box is not None:
            out[row["image"]].append([new[0], *box])
            src[row["image"]].append(int(row["box"]))
    if cfg.add_conf is not None:
        un = review[review["kind"] == "unlabelled"]
        for row in un.to_dict("records"):
            if _num(row.get("suspect")) >= cfg.add_conf:
                box = clip_xywh([float(row[k]) for k in ("cx", "cy", "w", "h")])
                if box is not None:
                    out.setdefault(row["image"], []).append([int(row["cls"]), *box])
                    src.setdefault(row["image"], []).append(-1)
                    counts["added"] += 1
    counts["labels_out"] = sum(len(v) for v in out.values())
    return out, src, counts


def rebox_candidates(review, cfg: RefineConfig = RefineConfig()) -> set[tuple[str, int]]:
    """The labels (``(image, box)``) the box rule moves in ``review`` with no gate (its own size offsets): what
    ``rebox_gate="persist"`` asks of the next review's moves.

    Examples:
        >>> import pandas as pd
        >>> row = {"kind": "label", "image": "a.jpg", "cls": 0, "cx": .5, "cy": .5, "w": .2, "h": .2,
        ...        "det_cls_f": 0, "det_conf_f": .9, "det_iou_f": .6, "det_cls_g": 0, "det_conf_g": .8, "det_iou_g": .6,
        ...        "det_iou_fg": .9, "det_cx": .5, "det_cy": .5, "det_w": .3, "det_h": .3}
        >>> rebox_candidates(pd.DataFrame([{**row, "box": 0}, {**row, "box": 1, "det_iou_f": .9, "det_iou_g": .9}]))
        {('a.jpg', 0)}
    """
    free = replace(cfg, rebox_gate="none", rebox_recall=None)
    rows = _label_rows(review)
    offsets = _offsets_of(rows, free)
    return {(r["image"], int(r["box"])) for r in rows if "reboxed" in refine_box(r, free, offsets)[1]}


def refine_due(epochs_done: int, start: int, every: int | None) -> bool:
    """Whether the in-run refinement (``refine_every``) runs before the next epoch: once ``start`` epochs are done,
    then every ``every`` epochs.

    Examples:
        >>> [e for e in range(12) if refine_due(e, 5, 3)]
        [5, 8, 11]
        >>> refine_due(5, 5, None)  # off
        False
    """
    return every is not None and epochs_done >= start and (epochs_done - start) % every == 0


def yolo_lines(boxes: list) -> str:
    """YOLO txt of ``[[cls, cx, cy, w, h], ...]``."""
    return "".join(f"{int(b[0])} {b[1]:.6f} {b[2]:.6f} {b[3]:.6f} {b[4]:.6f}\n" for b in boxes)


def split_images(entry) -> list[tuple[Path, Path]]:
    """``(image, its path inside the output split)`` for an Ultralytics split entry, as the dataset lists them:
    a folder's images with their sub-folders, unresolved (the review names a linked image by its link, as
    Ultralytics does); a list file or list through ``label_dataset.list_images``."""
    from .label_dataset import list_images, rel_name
    from .labeller import IMG_EXTS

    items = entry if isinstance(entry, (list, tuple)) else [entry]
    if len(items) == 1 and Path(items[0]).is_dir():
        d = Path(items[0])
        return sorted((f, f.relative_to(d)) for f in d.rglob("*") if f.suffix.lower() in IMG_EXTS and f.is_file())
    files, root = list_images(entry)
    return [(f, rel_name(f, root)) for f in files]


def prune_stale(out: Path, written: set[Path]) -> int:
    """Remove what an earlier refine into ``out`` left in its ``images/`` and ``labels/`` split folders and this one
    did not write (an image no longer in the source set would otherwise keep its old label and be trained on), and
    Ultralytics' label caches there; return how many files went. Only called on a refined set (``refine.json``)."""
    n = 0
    for kind in ("images", "labels"):
        for s in ("train", "val", "test"):
            d = out / kind / s
            if not d.is_dir():
                continue
            for f in sorted(d.rglob("*"), reverse=True):
                if (f.is_file() or f.is_symlink()) and f not in written:
                    f.unlink()
                    n += 1
                elif f.is_dir() and not f.is_symlink() and not any(f.iterdir()):
                    f.rmdir()
        for c in (out / kind).glob("*.cache") if (out / kind).is_dir() else ():
            c.unlink()
    return n


def write_refined(labels: dict[str, list], data: dict, out: str | Path, counts: dict, cfg: RefineConfig,
                  source: str = "", offsets: dict | None = None, floors: dict | None = None) -> Path:
    """Write the refined dataset (module docstring) and return its ``data.yaml``.

    Args:
        labels (dict): From :func:`refine_review`; keys relative to ``data["path"]`` (or absolute).
        data (dict): The source dataset as ``check_det_dataset`` resolves it (``path``, ``train``, ``names``, ...).
        out (str | Path): Output root.
        counts (dict): Written to ``refine.json`` with the settings.
        cfg (RefineConfig): Written to ``refine.json``.
        source (str): The review it came from, for ``refine.json``.
        offsets (dict): The size offsets the box rule took out (``review_size_offsets``), written to ``refine.json``
            by class name as ``size_offsets`` (the pair's detection over the label, per class: its size bias).
        floors (dict): The gate's per-class floors (``review_gate_floors``), written by class name as
            ``gate_floors``; None (not written) under the gates without them.
    """
    import yaml

    from .label_dataset import _link, label_path_of

    out = Path(out)
    if out.is_dir() and any(out.iterdir()) and not (out / "refine.json").is_file():
        raise FileExistsError(f"refine: {out} is not empty and holds no refine.json (not a refined set written "
                              f"here before); choose an empty or new --out")
    # a marker first, so that a refine interrupted midway can be run again into the same --out
    write_text_atomic(out / "refine.json", json.dumps({"source": source, "complete": False}))
    root = Path(data.get("path") or ".")
    written: set[Path] = set()
    by_file = {os.path.abspath(root / k): v for k, v in labels.items()}  # Path(root) / an absolute k is k
    files = split_images(data["train"])
    unknown = 0
    for f, rel in files:
        boxes = by_file.get(os.path.abspath(f))
        if boxes is None:  # not in the review: it had no label and no confident detection
            unknown += 1
            boxes = []
        written |= {out / "labels" / "train" / rel.with_suffix(".txt"), out / "images" / "train" / rel}
        write_text_atomic(out / "labels" / "train" / rel.with_suffix(".txt"), yolo_lines(boxes))
        _link(f, out / "images" / "train" / rel)
    splits = {}
    for s in ("val", "test"):
        if data.get(s):
            splits[s] = True
            for f, rel in split_images(data[s]):
                _link(f, out / "images" / s / rel)
                written.add(out / "images" / s / rel)
                gt = label_path_of(f)
                if gt.exists():
                    write_text_atomic(out / "labels" / s / rel.with_suffix(".txt"), gt.read_text())
                    written.add(out / "labels" / s / rel.with_suffix(".txt"))
    stale = prune_stale(out, written)
    names = {int(k): v for k, v in data["names"].items()}
    y = {"path": str(out.resolve()), "train": "images/train", "val": "images/val" if "val" in splits else "images/train",
         **({"test": "images/test"} if "test" in splits else {}), "names": names,
         **({"prompts": data["prompts"]} if data.get("prompts") else {})}
    write_text_atomic(out / "data.yaml", yaml.safe_dump(y, sort_keys=False))
    meta = {"source": source, "complete": True, "settings": asdict(cfg),
            "size_offsets": offsets_by_name(offsets or {}, names),
            **({} if floors is None else
               {"gate_floors": {str(names.get(c, c)): round(v, 3) for c, v in floors.items()}}),
            "counts": {**counts, "images": len(files), "images_not_in_review": unknown, "stale_files_removed": stale}}
    write_text_atomic(out / "refine.json", json.dumps(meta, indent=1))
    return out / "data.yaml"


def refine_run(review_csv: str | Path, out: str | Path, cfg: RefineConfig = RefineConfig(),
               data: str | dict | None = None, previous: str | Path | None = None) -> tuple[Path, dict]:
    """Refine a run's labels from its ``review.csv`` (or an in-run ``refine/review_e<E>.csv``); the dataset comes from
    the run's ``args.yaml`` unless given. ``previous``: an earlier review of the same labels, which
    ``rebox_gate="persist"`` needs (its moves, :func:`rebox_candidates`)."""
    import pandas as pd
    import yaml

    review_csv = Path(review_csv)
    if not review_csv.is_file():
        raise FileNotFoundError(f"refine: {review_csv} not found (a pair's run writes review.csv at its end)")
    if data is None:  # the run's folder: the review's own, or its parent for an in-run review (refine/review_e<E>.csv)
        found = [a for a in (review_csv.parent / "args.yaml", review_csv.parent.parent / "args.yaml") if a.is_file()]
        if not found:
            raise FileNotFoundError(f"refine: --data is needed, {review_csv.parent / 'args.yaml'} not found")
        data = yaml.safe_load(found[0].read_text())["data"]
    if not isinstance(data, dict):
        from ultralytics.data.utils import check_det_dataset

        from .resources import resolve_config

        data = check_det_dataset(str(resolve_config(str(data), "data")))
    review = pd.read_csv(review_csv)
    offsets, floors = review_size_offsets(review, cfg), review_gate_floors(review, cfg)
    moved_before = None
    if previous is not None:
        if not Path(previous).is_file():
            raise FileNotFoundError(f"refine: the previous review {previous} not found")
        moved_before = rebox_candidates(pd.read_csv(previous), cfg)
    labels, _, counts = refine_with_sources(review, cfg, offsets, floors, moved_before)
    return write_refined(labels, data, out, counts, cfg, source=str(review_csv), offsets=offsets,
                         floors=floors), counts


def _gate(v: str) -> float | None:
    return None if str(v).lower() in ("off", "none") else float(v)


def get_args_parser() -> argparse.ArgumentParser:
    """Arguments of ``python -m yolov5_coteach.refine``."""
    d = RefineConfig()
    p = argparse.ArgumentParser(description="Write a refined train label set from a pair's review.csv.")
    p.add_argument("csv", help="review.csv of a co-teaching run")
    p.add_argument("--out", required=True, help="output dataset root")
    p.add_argument("--data", default=None, help="the run's dataset yaml (default: from the run's args.yaml)")
    p.add_argument("--class-conf", type=_gate, default=d.class_conf, help="relabel gate, or 'off'")
    p.add_argument("--rebox", type=int, choices=(0, 1), default=int(d.rebox), help="move boxes (the rule: --rebox-to)")
    p.add_argument("--rebox-conf", type=_gate, default=d.rebox_conf,
                   help="move a box only where both models detect its class at this confidence (default: any for "
                        "'fix', 0.1 for 'detection')")
    p.add_argument("--rebox-to", choices=REBOX_TO, default=d.rebox_to,
                   help="fix: the review's agree-gate fix; detection: the pair's detection where the label overlaps "
                        "both models' detections by at least --rebox-iou LOW but not HIGH")
    p.add_argument("--rebox-iou", type=float, nargs=2, metavar=("LOW", "HIGH"), default=list(d.rebox_iou),
                   help="the 'detection' rule's IoU band (default 0.3 0.7)")
    p.add_argument("--rebox-full", type=_gate, default=d.rebox_full,
                   help="'detection' rule: move a box min(1, c / this) of the way to the detection, times "
                        "--rebox-blend (c: the less confident model's confidence), or 'off' (the default)")
    p.add_argument("--rebox-blend", type=float, default=d.rebox_blend,
                   help="'detection' rule: move a box this fraction of the way to the detection, edge by edge (default "
                        "0.8, since session 42; 1: all the way)")
    p.add_argument("--rebox-debias", type=int, choices=(0, 1), default=int(d.rebox_debias),
                   help="'detection' rule: take the pair's per-class size offset against the labels out of a moved "
                        "box (1, the default since session 40) or keep the raw detection (0)")
    p.add_argument("--rebox-gate", choices=REBOX_GATES, default=d.rebox_gate,
                   help="which labels the box rule may move: none (any it takes, the default), box (where the two "
                        "models' detections agree with each other better than with the label), class (classes whose "
                        "median such gap is above 0), spread (labels the pair disagrees with more than its two models "
                        "disagree with each other on 90%% of the class's objects), persist (labels the rule also moves "
                        "in --previous)")
    p.add_argument("--previous", default=None,
                   help="an earlier review of the same labels (e.g. the run's last refine/review_e<E>.csv): "
                        "--rebox-gate persist moves only the labels the rule moves in both")
    p.add_argument("--rebox-recall", type=_gate, default=d.rebox_recall,
                   help="move a class's boxes only where the pair finds at least this share of its labels (a class "
                        "it has not learned keeps them), or 'off' (the default)")
    p.add_argument("--add-conf", type=_gate, default=d.add_conf, help="add confident unlabelled detections, or 'off'")
    p.add_argument("--remove-conf", type=_gate, default=d.remove_conf,
                   help="remove boxes both drop and neither detects at this confidence (default off)")
    return p


def main(args: argparse.Namespace) -> Path:
    """Write the dataset, print its yaml and the counts."""
    cfg = RefineConfig(class_conf=args.class_conf, rebox=bool(args.rebox), rebox_conf=args.rebox_conf,
                       rebox_to=args.rebox_to, rebox_iou=tuple(args.rebox_iou), rebox_full=args.rebox_full,
                       rebox_blend=args.rebox_blend, rebox_debias=bool(args.rebox_debias), rebox_gate=args.rebox_gate,
                       rebox_recall=args.rebox_recall, add_conf=args.add_conf, remove_conf=args.remove_conf)
    y, counts = refine_run(args.csv, args.out, cfg, data=args.data, previous=args.previous)
    print(json.dumps(counts))
    meta = json.loads((Path(args.out) / "refine.json").read_text())
    offsets = meta["size_offsets"]
    if "gate_floors" in meta:
        print(f"--rebox-gate {args.rebox_gate} --rebox-recall {args.rebox_recall or 'off'}: a label moves where "
              f"its IoU with the pair is under (per class; a class left out moves nothing):",
              json.dumps(meta["gate_floors"]))
    print("size offsets taken out (the pair's detection / label, per class):", json.dumps(offsets) if offsets else "none")
    print(y)
    return y


if __name__ == "__main__":
    from .console import run

    run(main, get_args_parser().parse_args())
