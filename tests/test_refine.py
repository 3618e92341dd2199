"""Label refinement: each rule by hand on a review table, then a refined dataset written from a real run's review."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from yolov5_coteach.refine import RefineConfig, refine_review, refine_run


def _label(image, box, cls, cx, **kw):
    row = {"kind": "label", "image": image, "box": box, "cls": cls, "cx": cx, "cy": 0.5, "w": 0.2, "h": 0.2,
           "dropped_f": False, "dropped_g": False, "det_cls_f": np.nan, "det_conf_f": np.nan, "det_iou_f": np.nan,
           "det_cls_g": np.nan, "det_conf_g": np.nan, "det_iou_g": np.nan, "fix_cx": cx, "fix_cy": 0.5,
           "fix_w": 0.2, "fix_h": 0.2, "fix_weight": 0.0, "suspect": 0.5}
    row.update(kw)
    return row


def _seen(cls, conf_f, conf_g, iou=0.8):
    return {"det_cls_f": cls, "det_conf_f": conf_f, "det_iou_f": iou, "det_cls_g": cls, "det_conf_g": conf_g,
            "det_iou_g": iou}


def _review():
    rows = [
        _label("images/train/a.jpg", 1, 0, 0.3),  # untouched: no detection at all
        _label("images/train/a.jpg", 0, 1, 0.7, **_seen(2, 0.9, 0.6)),  # both say sign at >= 0.5: relabelled
        _label("images/train/b.jpg", 0, 1, 0.5, **_seen(2, 0.9, 0.4)),  # g at 0.4 only: kept as person
        _label("images/train/b.jpg", 1, 0, 0.2, **_seen(2, 0.9, 0.9, iou=0.3)),  # poor overlap: not the same object
        _label("images/train/c.jpg", 0, 2, 0.5, fix_cx=0.55, fix_w=0.1, fix_weight=0.7),  # the pair's fix
        _label("images/train/c.jpg", 1, 0, 0.1, dropped_f=True, dropped_g=True,
               **_seen(0, 0.05, 0.02)),  # dropped by both, seen by neither
        _label("images/train/c.jpg", 2, 0, 0.9, dropped_f=True, dropped_g=False, **_seen(0, 0.05, 0.02)),  # one drops
        {"kind": "unlabelled", "image": "images/train/d.jpg", "box": -1, "cls": 1, "cx": 0.5, "cy": 0.5, "w": 0.1,
         "h": 0.3, "suspect": 0.8},
        {"kind": "unlabelled", "image": "images/train/d.jpg", "box": -1, "cls": 0, "cx": 0.2, "cy": 0.5, "w": 0.1,
         "h": 0.1, "suspect": 0.55},
    ]
    df = pd.DataFrame(rows).sample(frac=1.0, random_state=0)  # the review is sorted by suspect, not by box
    return pd.read_csv(pd.io.common.StringIO(df.to_csv(index=False)))  # as review.csv reads back


def test_each_rule_by_hand():
    labels, counts = refine_review(_review(), RefineConfig(class_conf=0.5, rebox=True, add_conf=0.6, remove_conf=0.1,
                                                                rebox_to="fix"))
    assert labels["images/train/a.jpg"] == [[2, 0.7, 0.5, 0.2, 0.2], [0, 0.3, 0.5, 0.2, 0.2]]  # box order of the file
    assert [b[0] for b in labels["images/train/b.jpg"]] == [1, 0]
    assert labels["images/train/c.jpg"] == [[2, 0.55, 0.5, 0.1, 0.2], [0, 0.9, 0.5, 0.2, 0.2]]
    assert labels["images/train/d.jpg"] == [[1, 0.5, 0.5, 0.1, 0.3]]  # 0.55 is under the add gate
    assert counts == {"labels_in": 7, "labels_out": 7, "reclassed": 1, "reboxed": 1, "added": 1, "removed": 1}


def test_rules_off_give_the_labels_back():
    df = _review()
    labels, counts = refine_review(df, RefineConfig(class_conf=None, rebox=False, add_conf=None, remove_conf=None))
    lab = df[df.kind == "label"]
    assert counts["labels_out"] == len(lab) and sum(counts[k] for k in ("reclassed", "reboxed", "added", "removed")) == 0
    for _, r in lab.iterrows():
        assert labels[r["image"]][int(r["box"])] == [int(r["cls"]), r["cx"], r["cy"], r["w"], r["h"]]
    assert "images/train/d.jpg" not in labels


def test_box_to_the_detection_by_hand():
    det = {"det_cx": 0.52, "det_cy": 0.5, "det_w": 0.12, "det_h": 0.2}
    rows = [
        _label("images/train/a.jpg", 0, 0, 0.5, **_seen(0, 0.3, 0.15, iou=0.55), **det),  # loose: both see it smaller
        _label("images/train/a.jpg", 1, 0, 0.2, **_seen(0, 0.9, 0.9, iou=0.85), **det),  # the pair agrees: stays
        _label("images/train/b.jpg", 0, 1, 0.5, **_seen(0, 0.9, 0.9, iou=0.55), **det),  # another class: not moved
        _label("images/train/b.jpg", 1, 0, 0.8, **_seen(0, 0.9, 0.05, iou=0.55), **det),  # g at 0.05 only
        _label("images/train/c.jpg", 0, 0, 0.5, **_seen(0, 0.9, 0.9, iou=0.2), **det),  # another object
        _label("images/train/c.jpg", 1, 2, 0.1, **_seen(2, 0.4, 0.4, iou=0.6), **det,
               fix_cx=0.3, fix_weight=1.0),  # the agree fix is not used by this rule
    ]
    df = pd.read_csv(pd.io.common.StringIO(pd.DataFrame(rows).to_csv(index=False)))
    labels, counts = refine_review(df, RefineConfig(class_conf=None, add_conf=None, rebox_blend=1.0))  # all the way
    assert labels["images/train/a.jpg"] == [[0, 0.52, 0.5, 0.12, 0.2], [0, 0.2, 0.5, 0.2, 0.2]]
    assert labels["images/train/b.jpg"] == [[1, 0.5, 0.5, 0.2, 0.2], [0, 0.8, 0.5, 0.2, 0.2]]
    assert labels["images/train/c.jpg"] == [[0, 0.5, 0.5, 0.2, 0.2], [2, 0.52, 0.5, 0.12, 0.2]]
    assert counts["reboxed"] == 2
    default, counts = refine_review(df, RefineConfig(class_conf=None, add_conf=None))  # the default: 80 % of the way
    # a: x edges 0.4 / 0.6 -> the detection's 0.46 / 0.58: 0.448 / 0.584; c: 0.0 / 0.2 -> 0.368 / 0.504
    assert default["images/train/a.jpg"] == [[0, pytest.approx(0.516), 0.5, pytest.approx(0.136), 0.2],
                                             [0, 0.2, 0.5, 0.2, 0.2]]
    assert default["images/train/c.jpg"][1] == [2, pytest.approx(0.436), 0.5, pytest.approx(0.136), 0.2]
    assert default["images/train/b.jpg"] == labels["images/train/b.jpg"] and counts["reboxed"] == 2
    labels, counts = refine_review(df, RefineConfig(class_conf=None, add_conf=None, rebox_to="detection",
                                                     rebox_conf=0.2, rebox_iou=(0.1, 0.6), rebox_blend=1.0))
    assert labels["images/train/a.jpg"][0] == [0, 0.5, 0.5, 0.2, 0.2]  # g at 0.15 is under the raised gate
    assert labels["images/train/c.jpg"] == [[0, 0.52, 0.5, 0.12, 0.2], [2, 0.1, 0.5, 0.2, 0.2]]  # 0.2 in, 0.6 out
    assert counts["reboxed"] == 1
    labels, counts = refine_review(df, RefineConfig(class_conf=None, add_conf=None, rebox_full=0.5,
                                                     rebox_blend=1.0))  # part-way, by the confidence alone
    # a: x edges 0.4 / 0.6 -> the detection's 0.46 / 0.58, g at 0.15: 30 % of the way, 0.418 / 0.594
    assert labels["images/train/a.jpg"][0] == [0, 0.506, 0.5, 0.176, 0.2]
    # c: x edges 0.0 / 0.2 -> 0.46 / 0.58, both at 0.4: 80 % of the way, 0.368 / 0.504
    assert labels["images/train/c.jpg"][1] == [2, 0.436, 0.5, 0.136, 0.2] and counts["reboxed"] == 2
    labels, counts = refine_review(df, RefineConfig(class_conf=None, add_conf=None, rebox_blend=0.5))  # half-way
    # a: x edges 0.4 / 0.6 -> 0.46 / 0.58 half-way: 0.43 / 0.59; c: 0.0 / 0.2 -> 0.23 / 0.39; b and the agreed box stay
    assert labels["images/train/a.jpg"] == [[0, pytest.approx(0.51), 0.5, pytest.approx(0.16), 0.2],
                                            [0, 0.2, 0.5, 0.2, 0.2]]
    assert labels["images/train/c.jpg"][1] == [2, pytest.approx(0.31), 0.5, pytest.approx(0.16), 0.2]
    assert labels["images/train/b.jpg"] == [[1, 0.5, 0.5, 0.2, 0.2], [0, 0.8, 0.5, 0.2, 0.2]] and counts["reboxed"] == 2
    labels, _ = refine_review(df, RefineConfig(class_conf=None, add_conf=None, rebox_blend=0.5, rebox_full=0.5))
    # the two fractions multiply: a, g at 0.15: 0.3 * 0.5 = 15 % of the way, x edges 0.409 / 0.597
    assert labels["images/train/a.jpg"][0] == [0, pytest.approx(0.503), 0.5, pytest.approx(0.188), 0.2]
    from yolov5_coteach.refine import get_args_parser

    assert get_args_parser().parse_args(["r.csv", "--out", "o", "--rebox-full", "0.5"]).rebox_full == 0.5
    assert get_args_parser().parse_args(["r.csv", "--out", "o"]).rebox_full is None  # the whole way by default
    assert get_args_parser().parse_args(["r.csv", "--out", "o"]).rebox_debias == 1
    assert get_args_parser().parse_args(["r.csv", "--out", "o", "--rebox-blend", "0.8"]).rebox_blend == 0.8
    assert get_args_parser().parse_args(["r.csv", "--out", "o"]).rebox_blend == 0.8  # the default since session 42


def test_rebox_gates_by_hand():
    """``rebox_gate``: ``box`` moves a label only where the two models' detections agree with each other (det_iou_fg)
    better than either agrees with the label; ``class`` moves a class's labels only where its median such gap is
    above 0 over at least ten labels; ``none`` (the default) moves whatever the detection rule takes."""
    det = {"det_cx": 0.52, "det_cy": 0.5, "det_w": 0.12, "det_h": 0.2}
    loose = [_label(f"images/train/l{i}.jpg", 0, 0, 0.5, **_seen(0, 0.6, 0.6, iou=0.55), **det, det_iou_fg=0.8)
             for i in range(10)]  # class 0: the pair agrees with itself (0.8) far better than with the label (0.55)
    noisy = [_label(f"images/train/n{i}.jpg", 0, 1, 0.5, **_seen(1, 0.6, 0.6, iou=0.6), **det, det_iou_fg=0.5)
             for i in range(10)]  # class 1: each model errs its own way (0.5 with each other, 0.6 with the label)
    odd = [_label("images/train/o.jpg", 0, 1, 0.5, **_seen(1, 0.6, 0.6, iou=0.6), **det, det_iou_fg=0.9),
           _label("images/train/o.jpg", 1, 0, 0.5, **_seen(0, 0.6, 0.6, iou=0.6), **det)]  # no det_iou_fg: unknown
    df = pd.read_csv(pd.io.common.StringIO(pd.DataFrame(loose + noisy + odd).to_csv(index=False)))
    base = dict(class_conf=None, add_conf=None, rebox_blend=1.0, rebox_debias=False)
    moved = lambda lab: sorted((k, i) for k, v in lab.items() for i, b in enumerate(v) if b[3] != 0.2)
    lab, counts = refine_review(df, RefineConfig(**base))  # every label is in the rule's IoU band: all 22 move
    assert counts["reboxed"] == 22
    lab, counts = refine_review(df, RefineConfig(**base, rebox_gate="box"))
    assert moved(lab) == sorted([(f"images/train/l{i}.jpg", 0) for i in range(10)] + [("images/train/o.jpg", 0)])
    assert counts["reboxed"] == 11 and lab["images/train/l0.jpg"][0] == [0, 0.52, 0.5, 0.12, 0.2]
    lab, counts = refine_review(df, RefineConfig(**base, rebox_gate="class"))  # class 0: median gap 0.25 over 10
    # (the 11th class-0 label has no det_iou_fg: it does not count, but its class moves); class 1: median -0.1
    assert moved(lab) == sorted([(f"images/train/l{i}.jpg", 0) for i in range(10)] + [("images/train/o.jpg", 1)])
    lab, counts = refine_review(df.iloc[1:], RefineConfig(**base, rebox_gate="class"))  # class 0 with 9: too few
    assert counts["reboxed"] == 0
    # spread: class 0's pair IoUs are all 0.8, so its floor is 0.8 and its labels (IoU 0.55 and 0.6) move; class 1's
    # are 0.5 ten times and 0.9 once: its 10th percentile, 0.5, is under its labels' 0.6, so none of class 1 moves
    lab, counts = refine_review(df, RefineConfig(**base, rebox_gate="spread"))
    assert moved(lab) == sorted([(f"images/train/l{i}.jpg", 0) for i in range(10)] + [("images/train/o.jpg", 1)])
    from yolov5_coteach.refine import _label_rows, gate_floors

    assert gate_floors(_label_rows(df), RefineConfig(rebox_gate="spread")) == {0: pytest.approx(0.8),
                                                                              1: pytest.approx(0.5)}
    assert gate_floors(_label_rows(df), RefineConfig(rebox_gate="box")) is None
    with pytest.raises(ValueError, match="rebox_gate"):
        RefineConfig(rebox_gate="peer")
    with pytest.raises(ValueError, match="det_iou_fg"):  # an older review queue: the gates cannot read it
        refine_review(df.drop(columns=["det_iou_fg"]), RefineConfig(rebox_gate="spread"))
    assert refine_review(df.drop(columns=["det_iou_fg"]), RefineConfig(**base))[1]["reboxed"] == 22
    from yolov5_coteach.config import REFINE_GATES
    from yolov5_coteach.refine import REBOX_GATES, get_args_parser

    assert REFINE_GATES == REBOX_GATES and RefineConfig().rebox_gate == "none"
    assert get_args_parser().parse_args(["r.csv", "--out", "o", "--rebox-gate", "box"]).rebox_gate == "box"


def test_persist_gate_moves_only_what_the_review_before_moved_too(tmp_path):
    """``rebox_gate="persist"``: a label moves only where the box rule, ungated, also moves it in the review before
    (``rebox_candidates``); without that review nothing may be assumed, so it is required."""
    from yolov5_coteach.refine import rebox_candidates, refine_with_sources

    det = {"det_cx": 0.52, "det_cy": 0.5, "det_w": 0.12, "det_h": 0.2, "det_iou_fg": 0.8}
    off = _seen(0, 0.6, 0.6, iou=0.55)  # in the rule's IoU band (0.3, 0.7): the rule moves it
    on = _seen(0, 0.6, 0.6, iou=0.9)  # the pair agrees with the label: the rule leaves it
    rows = lambda a, b, c: [_label("images/train/a.jpg", 0, 0, 0.5, **a, **det),
                            _label("images/train/a.jpg", 1, 0, 0.2, **b, **det),
                            _label("images/train/b.jpg", 0, 0, 0.5, **c, **det)]
    as_read = lambda r: pd.read_csv(pd.io.common.StringIO(pd.DataFrame(r).to_csv(index=False)))
    before, now = as_read(rows(off, off, on)), as_read(rows(off, on, off))
    base = dict(class_conf=None, add_conf=None, rebox_blend=1.0, rebox_debias=False)
    assert rebox_candidates(before, RefineConfig(**base)) == {("images/train/a.jpg", 0), ("images/train/a.jpg", 1)}
    cfg = RefineConfig(**base, rebox_gate="persist")
    assert rebox_candidates(before, cfg) == rebox_candidates(before, RefineConfig(**base))  # ungated, any gate
    moved = refine_with_sources(now, cfg, moved_before=rebox_candidates(before, cfg))
    assert moved[2]["reboxed"] == 1  # a.jpg box 0 moved both times; a.jpg 1 only before, b.jpg 0 only now
    assert moved[0]["images/train/a.jpg"][0] == [0, 0.52, 0.5, 0.12, 0.2]
    assert moved[0]["images/train/b.jpg"][0] == [0, 0.5, 0.5, 0.2, 0.2]
    assert refine_with_sources(now, RefineConfig(**base))[2]["reboxed"] == 2  # no gate: both of now's
    assert refine_with_sources(now, cfg, moved_before=set())[2]["reboxed"] == 0  # no review before: nothing moves
    with pytest.raises(ValueError, match="persist.*previous"):
        refine_with_sources(now, cfg)
    # the command line takes the review before as --previous
    from yolov5_coteach.refine import get_args_parser

    a = get_args_parser().parse_args(["r.csv", "--out", "o", "--rebox-gate", "persist", "--previous", "p.csv"])
    assert (a.rebox_gate, a.previous) == ("persist", "p.csv")


def test_recall_gate_by_hand():
    """``rebox_recall``: a class's labels move only where both models find at least that share of them (its class,
    confidence >= 0.1, IoU >= 0.3 with the label). Class 0: 4 of 5 labels found; class 1: 2 of 5 (three are found by
    f only, or at a confidence of 0.05, or at IoU 0.2). It composes with ``rebox_gate``."""
    det = {"det_cx": 0.52, "det_cy": 0.5, "det_w": 0.12, "det_h": 0.2, "det_iou_fg": 0.8}
    rows = [_label(f"images/train/a{i}.jpg", 0, 0, 0.5, **_seen(0, 0.6, 0.6, iou=0.55), **det) for i in range(4)]
    rows += [_label("images/train/a4.jpg", 0, 0, 0.5)]  # not found at all
    rows += [_label(f"images/train/p{i}.jpg", 0, 1, 0.5, **_seen(1, 0.6, 0.6, iou=0.55), **det) for i in range(2)]
    rows += [_label("images/train/p2.jpg", 0, 1, 0.5, **{**_seen(1, 0.6, 0.6, iou=0.55), "det_cls_g": 0}, **det),
             _label("images/train/p3.jpg", 0, 1, 0.5, **_seen(1, 0.6, 0.05, iou=0.55), **det),
             _label("images/train/p4.jpg", 0, 1, 0.5, **_seen(1, 0.6, 0.6, iou=0.2), **det)]
    df = pd.DataFrame(rows)
    base = dict(class_conf=None, add_conf=None, rebox_blend=1.0, rebox_debias=False)
    moved = lambda lab: sorted(k for k, v in lab.items() for b in v if b[3] != 0.2)
    assert moved(refine_review(df, RefineConfig(**base))[0]) == sorted(
        [f"images/train/a{i}.jpg" for i in range(4)] + ["images/train/p0.jpg", "images/train/p1.jpg"])
    for r, want in ((0.4, 6), (0.41, 4), (0.8, 4), (0.81, 0)):  # class 1 at 2 / 5 = 0.4, class 0 at 4 / 5 = 0.8
        assert refine_review(df, RefineConfig(**base, rebox_recall=r))[1]["reboxed"] == want, r
    lab, counts = refine_review(df, RefineConfig(**base, rebox_recall=0.5))
    assert moved(lab) == [f"images/train/a{i}.jpg" for i in range(4)]
    from yolov5_coteach.refine import _label_rows, gate_floors, known_classes

    assert known_classes(_label_rows(df), RefineConfig(rebox_recall=0.5)) == {0: True, 1: False}
    assert gate_floors(_label_rows(df), RefineConfig(rebox_recall=0.5)) == {0: 1.01, 1: 0.0}
    assert gate_floors(_label_rows(df), RefineConfig()) is None
    # with the box gate too: class 1 stays, and in class 0 only where det_iou_fg beats the label's IoU
    df.loc[1, "det_iou_fg"] = 0.5
    lab, counts = refine_review(df, RefineConfig(**base, rebox_gate="box", rebox_recall=0.5))
    assert moved(lab) == ["images/train/a0.jpg", "images/train/a2.jpg", "images/train/a3.jpg"]
    with pytest.raises(ValueError, match="rebox_recall"):
        RefineConfig(rebox_recall=0.0)
    from yolov5_coteach.refine import get_args_parser

    assert get_args_parser().parse_args(["r.csv", "--out", "o"]).rebox_recall is None
    assert get_args_parser().parse_args(["r.csv", "--out", "o", "--rebox-recall", "0.5"]).rebox_recall == 0.5


def test_the_pairs_size_offset_is_taken_out_of_a_moved_box():
    """rebox_debias: ten class-0 labels the pair agrees with (IoU 0.8, not moved) all drawn 1.2 x wider and 0.9 x
    as tall by the pair, and one loose label it moves; class 1 has too few labels for an offset."""
    agreed = [_label("images/train/a.jpg", i, 0, 0.5, **_seen(0, 0.9, 0.9, iou=0.8), det_cx=0.5, det_cy=0.5,
                     det_w=0.24, det_h=0.18) for i in range(10)]
    loose = _label("images/train/b.jpg", 0, 0, 0.5, **_seen(0, 0.9, 0.9, iou=0.5), det_cx=0.5, det_cy=0.5,
                   det_w=0.12, det_h=0.27)  # the pair sees it narrower and taller than its label
    other = _label("images/train/c.jpg", 0, 1, 0.5, **_seen(1, 0.9, 0.9, iou=0.5), det_cx=0.5, det_cy=0.5,
                   det_w=0.12, det_h=0.27)
    df = pd.DataFrame([*agreed, loose, other])
    # offsets: the geometric means over the 11 class-0 labels: w (1.2^10 * 0.6)^(1/11), h (0.9^10 * 1.35)^(1/11)
    ow, oh = (1.2 ** 10 * 0.6) ** (1 / 11), (0.9 ** 10 * 1.35) ** (1 / 11)
    from yolov5_coteach.refine import size_offsets

    offsets = size_offsets(df.to_dict("records"))
    assert list(offsets) == [0] and offsets[0] == pytest.approx((ow, oh))
    cfg = RefineConfig(class_conf=None, add_conf=None, rebox_blend=1.0)  # all the way: the offset alone
    labels, counts = refine_review(df, cfg)
    assert counts["reboxed"] == 2 and labels["images/train/a.jpg"] == [[0, 0.5, 0.5, 0.2, 0.2]] * 10
    assert labels["images/train/b.jpg"][0][3:] == pytest.approx([0.12 / ow, 0.27 / oh], abs=1e-6)
    assert labels["images/train/c.jpg"][0][3:] == [0.12, 0.27]  # class 1: no offset, the raw detection
    raw, _ = refine_review(df, RefineConfig(class_conf=None, add_conf=None, rebox_debias=False, rebox_blend=1.0))
    assert raw["images/train/b.jpg"][0][3:] == [0.12, 0.27]
    from yolov5_coteach.refine import refine_with_sources, review_size_offsets

    assert review_size_offsets(df, cfg) == offsets  # what the in-run log and refine.json report
    assert review_size_offsets(df, RefineConfig(rebox_debias=False)) == {}
    assert review_size_offsets(df, RefineConfig(rebox_to="fix")) == {}  # the fix rule takes none out
    given, _, _ = refine_with_sources(df, cfg, {0: (2.0, 0.5)})  # offsets passed in are the ones taken out
    assert given["images/train/b.jpg"][0][3:] == [0.06, 0.54]


def test_the_in_run_log_names_each_offset():
    from yolov5_coteach.trainer import _offsets_line

    names = {"0": "car", "1": "person", "2": "sign"}  # as a data yaml may key them
    assert _offsets_line({0: (1.0512, 1.06), 2: (0.8, 1.25)}, {"names": names}) == \
        "size offsets w x h: car 1.051x1.06, sign 0.8x1.25"
    assert _offsets_line({}, {"names": names}) == "size offsets w x h: none"
    from yolov5_coteach.trainer import _gate_line

    assert _gate_line(RefineConfig(), None, {"names": names}) == ""
    assert _gate_line(RefineConfig(rebox_gate="class"), {0: 1.0, 1: 0.0, 2: 1.0}, {"names": names}) == (
        "; boxes may move (gate class): car, sign")
    assert _gate_line(RefineConfig(rebox_gate="class"), {1: 0.0}, {"names": names}).endswith("no class")
    assert _gate_line(RefineConfig(rebox_gate="spread"), {0: 0.7123, 2: 0.65}, {"names": names}) == (
        "; boxes may move (gate spread) under IoU car 0.712, sign 0.65")
    assert "agrees with itself" in _gate_line(RefineConfig(rebox_gate="box"), None, {"names": names})
    assert _gate_line(RefineConfig(rebox_recall=0.5), {0: 1.01, 1: 0.0, 2: 1.01}, {"names": names}) == (
        "; boxes may move (gate none, recall >= 0.5): car, sign")
    assert _gate_line(RefineConfig(rebox_gate="class", rebox_recall=0.5), {0: 1.0, 1: 0.0}, {"names": names}) == (
        "; boxes may move (gate class, recall >= 0.5): car")
    assert _gate_line(RefineConfig(rebox_gate="spread", rebox_recall=0.5), {0: 0.7, 1: 0.0}, {"names": names}) == (
        "; boxes may move (gate spread, recall >= 0.5) under IoU car 0.7, person 0.0")


def test_bad_input():
    with pytest.raises(ValueError, match="not a review queue"):
        refine_review(pd.DataFrame({"image": ["x.jpg"]}))
    with pytest.raises(ValueError, match="class_conf"):
        RefineConfig(class_conf=1.5)
    with pytest.raises(ValueError, match="rebox_to"):
        RefineConfig(rebox_to="peer")
    with pytest.raises(ValueError, match="rebox_iou"):
        RefineConfig(rebox_iou=(0.7, 0.3))
    with pytest.raises(ValueError, match="rebox_full"):
        RefineConfig(rebox_full=0.0)
    with pytest.raises(ValueError, match="rebox_blend"):
        RefineConfig(rebox_blend=1.5)


@pytest.mark.slow
def test_refined_dataset_from_a_run(coteach_run, tiny_demo, tmp_path):
    import yaml
    from ultralytics.data.utils import check_det_dataset

    from yolov5_coteach.compat import build_yolo_dataset

    t = coteach_run
    root = tiny_demo.parent / "demo"
    out = tmp_path / "refined"
    y, counts = refine_run(t.save_dir / "review.csv", out)  # the dataset from the run's args.yaml
    meta = json.loads((out / "refine.json").read_text())
    assert meta["counts"]["images"] == 16 and meta["settings"]["class_conf"] == 0.5
    assert "gate_floors" not in meta  # only the class and spread gates write them
    refine_run(t.save_dir / "review.csv", tmp_path / "gated", RefineConfig(rebox_gate="class"))
    gated = json.loads((tmp_path / "gated" / "refine.json").read_text())
    assert gated["settings"]["rebox_gate"] == "class" and gated["gate_floors"] == {}  # a 2-epoch pair sees nothing
    n_in = sum(len(f.read_text().split("\n")) - 1 for f in (root / "labels" / "train").glob("*.txt"))
    assert counts["labels_in"] == n_in
    written = sorted((out / "labels" / "train").glob("*.txt"))
    assert len(written) == 16 and sum(len(f.read_text().splitlines()) for f in written) == counts["labels_out"]
    for f in written:  # YOLO txt inside the image
        for ln in f.read_text().splitlines():
            c, *xywh = ln.split()
            assert 0 <= int(c) < 3 and all(0.0 <= float(v) <= 1.0 for v in xywh)
    val = sorted((out / "labels" / "val").glob("*.txt"))  # val keeps its own labels
    assert [f.read_text() for f in val] == [(root / "labels" / "val" / f.name).read_text() for f in val] and val
    data = check_det_dataset(str(y))
    assert yaml.safe_load(y.read_text())["names"] == {0: "car", 1: "person", 2: "sign"}
    ds = build_yolo_dataset(t.args, data["train"], 4, data, mode="val")  # Ultralytics reads it as a dataset
    assert len(ds) == 16 and sum(len(lb["cls"]) for lb in ds.labels) == counts["labels_out"]
    # nothing to change: the same labels, box for box
    y2, c2 = refine_run(t.save_dir / "review.csv", tmp_path / "same",
                        RefineConfig(class_conf=None, rebox=False, add_conf=None))
    for f in (root / "labels" / "train").glob("*.txt"):
        a = np.loadtxt(f, ndmin=2)
        b = np.loadtxt(tmp_path / "same" / "labels" / "train" / f.name, ndmin=2)
        assert a.shape == b.shape and np.allclose(a, b, atol=2e-5)
    with pytest.raises(FileNotFoundError, match="review.csv"):
        refine_run(tmp_path / "nope" / "review.csv", tmp_path / "x")


@pytest.mark.slow
def test_refine_rounds_train_a_second_pair(tiny_demo, tmp_path):
    import yaml

    from yolov5_coteach.cli import get_args_parser, main

    args = ["--data", str(tiny_demo), "--project", str(tmp_path), "--cfg", "yolov5n.yaml", "--imgsz", "64",
            "--batch-size", "8", "--device", "cpu", "--workers", "0", "--no-plots", "--noise-rate", "0.3",
            "--ramp-epochs", "1", "--epochs", "1", "--name", "r", "--refine-rounds", "1"]
    t = main(get_args_parser().parse_args([*args, "--refine-gate", "class"]))
    assert t.save_dir == tmp_path / "r-refined1" and t.best.is_file() and t.best_g.is_file()
    refined = tmp_path / "r" / "refined"
    assert yaml.safe_load((t.save_dir / "args.yaml").read_text())["data"] == str(refined / "data.yaml")
    meta = json.loads((refined / "refine.json").read_text())
    assert meta["source"] == str(tmp_path / "r" / "review.csv") and meta["counts"]["images"] == 16
    assert meta["settings"]["rebox_gate"] == "class" and "gate_floors" in meta  # the run's gate
    assert (t.save_dir / "review.csv").is_file()  # the second pair has its own queue: a third round could follow
    assert [r["save_dir"] for r in t.rounds] == [str(tmp_path / "r"), str(t.save_dir)]  # each round's own summary
    assert t.rounds[-1]["f"] == t.metrics and "g" in t.rounds[0]
    for bad in (["--mode", "none"], ["--hyp", "hyp.base.yaml"], ["--set", "review=false"]):  # refused before training
        with pytest.raises(ValueError, match="co-teaching pair"):
            main(get_args_parser().parse_args([*args, *bad]))
    assert not (tmp_path / "r2").exists()


@pytest.mark.slow
def test_refine_warm_starts_each_model_from_its_own_last_weights(tiny_demo, tmp_path, monkeypatch):
    import yaml

    from yolov5_coteach.cli import get_args_parser, main
    from yolov5_coteach.compat import unwrap_model
    from yolov5_coteach.trainer import CoTeachTrainer, load_weights

    starts = []
    init = CoTeachTrainer.__init__

    def spy(self, *a, **k):  # each round's two models as training begins
        init(self, *a, **k)
        self.add_callback("on_train_start", lambda tr: starts.append(
            {r: getattr(unwrap_model(tr.model), f"model_{r}").model[0].conv.weight.detach().clone() for r in "fg"}))

    monkeypatch.setattr(CoTeachTrainer, "__init__", spy)
    args = ["--data", str(tiny_demo), "--project", str(tmp_path), "--cfg", "yolov5n.yaml", "--imgsz", "64",
            "--batch-size", "8", "--device", "cpu", "--workers", "0", "--no-plots", "--ramp-epochs", "1",
            "--epochs", "1", "--name", "w", "--refine-rounds", "1", "--refine-warm", "1"]
    t = main(get_args_parser().parse_args(args))
    first = tmp_path / "w" / "weights"
    assert yaml.safe_load((t.save_dir / "args.yaml").read_text())["pretrained"] == str(first / "last.pt")
    assert yaml.safe_load((t.save_dir / "coteach.yaml").read_text())["weights_g"] == str(first / "last_g.pt")
    assert len(starts) == 2
    for r, pt in (("f", "last.pt"), ("g", "last_g.pt")):
        w = load_weights(first / pt).model[0].conv.weight.float()
        assert torch.equal(starts[1][r].float(), w)  # round 2 starts where round 1's model ended
        assert not torch.equal(starts[0][r].float(), w)  # which is not where round 1 started
    assert not torch.equal(starts[1]["f"], starts[1]["g"])  # each from its own


def test_label_quality_benchmark_by_hand():
    import doctest
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "refine_labels", Path(__file__).resolve().parents[1] / "benchmarks" / "refine_labels.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = doctest.testmod(mod)
    assert res.attempted > 0 and res.failed == 0
    c = {"a": np.array([[1, 0.5, 0.5, 0.1, 0.4]])}
    q = mod.label_quality({"a": np.array([[1, 0.5, 0.5, 0.1, 0.32]]), "b": np.array([[0, 0.5, 0.5, 0.2, 0.2]])}, c)
    assert (q["tp50"], q["tp75"], q["background"], q["missed"], q["mean_iou"]) == (1, 1, 1, 0, 0.8)  # 0.8 of the height


def test_linked_nested_images_keep_their_folders(tiny_demo, tmp_path):
    """A dataset as label_owlv2.py writes it: train images are links, here in sub-folders; the review names them by
    the link (relative to the dataset root), and the refined set keeps each image's folder and label."""
    import os

    from yolov5_coteach.refine import write_refined

    src = tiny_demo.parent / "demo"
    root = tmp_path / "ds"
    rows = []
    for i, im in enumerate(sorted((src / "images" / "train").glob("*.jpg"))[:4]):
        rel = Path("images/train") / f"part{i % 2}" / im.name
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        os.symlink(im.resolve(), root / rel)
        for j, ln in enumerate((src / "labels" / "train" / f"{im.stem}.txt").read_text().splitlines()):
            c, cx, cy, w, h = (float(v) for v in ln.split())
            rows.append({"kind": "label", "image": str(rel), "box": j, "cls": int(c), "cx": cx, "cy": cy, "w": w,
                         "h": h})
    labels, counts = refine_review(pd.DataFrame(rows), RefineConfig(class_conf=None, rebox=False, add_conf=None))
    data = {"path": str(root), "train": str(root / "images" / "train"), "names": {0: "car", 1: "person", 2: "sign"}}
    write_refined(labels, data, tmp_path / "out", counts, RefineConfig(), offsets={0: (1.05261, 0.9)})
    got = sorted(p.relative_to(tmp_path / "out" / "labels" / "train") for p in
                 (tmp_path / "out" / "labels" / "train").rglob("*.txt"))
    assert [p.parent.name for p in got] == ["part0", "part0", "part1", "part1"]
    for p in got:
        a = np.loadtxt(tmp_path / "out" / "labels" / "train" / p, ndmin=2)
        b = np.loadtxt(src / "labels" / "train" / p.name, ndmin=2)
        assert a.shape == b.shape and np.allclose(a, b, atol=2e-5)
    meta = json.loads((tmp_path / "out" / "refine.json").read_text())
    assert meta["counts"]["images_not_in_review"] == 0 and meta["counts"]["images"] == 4
    assert meta["size_offsets"] == {"car": {"w": 1.053, "h": 0.9}}  # by class name, rounded


def test_refining_again_into_the_same_out_replaces_the_set(tiny_demo, tmp_path):
    """A second refine into the same ``--out`` from a smaller train set leaves no label or link of the first behind
    (Ultralytics would train on a stale label file), and an ``--out`` that is not a refined set is refused."""
    import shutil

    from yolov5_coteach.refine import write_refined

    src = tiny_demo.parent / "demo"
    out = tmp_path / "out"
    cfg = RefineConfig(class_conf=None, rebox=False, add_conf=None)

    def refine(images):
        root = tmp_path / "ds"
        shutil.rmtree(root, ignore_errors=True)
        (root / "images" / "train").mkdir(parents=True)
        rows = []
        for im in images:
            shutil.copy(im, root / "images" / "train" / im.name)
            for j, ln in enumerate((src / "labels" / "train" / f"{im.stem}.txt").read_text().splitlines()):
                c, cx, cy, w, h = (float(v) for v in ln.split())
                rows.append({"kind": "label", "image": f"images/train/{im.name}", "box": j, "cls": int(c), "cx": cx,
                             "cy": cy, "w": w, "h": h})
        labels, counts = refine_review(pd.DataFrame(rows), cfg)
        data = {"path": str(root), "train": str(root / "images" / "train"), "names": {0: "car", 1: "person"}}
        write_refined(labels, data, out, counts, cfg)
        return json.loads((out / "refine.json").read_text())

    ims = sorted((src / "images" / "train").glob("*.jpg"))[:4]
    assert refine(ims)["counts"]["stale_files_removed"] == 0
    (out / "labels" / "train.cache").write_text("stale")  # as Ultralytics leaves it after a first training
    meta = refine(ims[1:])
    assert meta["complete"] and meta["counts"]["stale_files_removed"] == 2  # the first image's label and its link
    assert sorted(p.name for p in (out / "labels" / "train").iterdir()) == sorted(f"{i.stem}.txt" for i in ims[1:])
    assert sorted(p.name for p in (out / "images" / "train").iterdir()) == sorted(i.name for i in ims[1:])
    assert not (out / "labels" / "train.cache").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("a user's folder")
    with pytest.raises(FileExistsError, match="refine.json"):
        write_refined({}, {"path": str(tmp_path), "train": str(tmp_path / "ds" / "images" / "train"),
                           "names": {0: "car"}}, tmp_path / "mine", {}, cfg)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "a user's folder"


def test_sources_tie_each_refined_box_to_its_label_row():
    from yolov5_coteach.refine import refine_with_sources

    labels, src, counts = refine_with_sources(_review(), RefineConfig(remove_conf=0.1, add_conf=0.6, rebox_to="fix"))
    assert labels == refine_review(_review(), RefineConfig(remove_conf=0.1, add_conf=0.6, rebox_to="fix"))[0]
    assert src == {"images/train/a.jpg": [0, 1], "images/train/b.jpg": [0, 1], "images/train/c.jpg": [0, 2],
                   "images/train/d.jpg": [-1]}  # c's box 1 removed (dropped by both, seen by neither), d's one added
    assert [len(v) for v in labels.values()] == [len(v) for v in src.values()] and counts["removed"] == 1


def test_refined_labels_replace_an_images_labels_with_their_box_ids(tiny_demo):
    from conftest import augment_free_train_set

    ds = augment_free_train_set(tiny_demo, 4)
    ds.enable_box_ids()
    i = next(k for k, lb in enumerate(ds.labels) if len(lb["cls"]) >= 2)
    f, before = ds.labels[i]["im_file"], {k: ds.labels[i][k].copy() for k in ("cls", "bboxes")}
    start = ds.box_id_start[f]
    rows = np.array([[2.0, 0.5, 0.5, 0.2, 0.3], [0.0, 0.2, 0.3, 0.1, 0.1]], np.float32)  # its row 1 moved, one added
    ds.refined = {f: (rows, np.array([1, -1]))}
    lb = ds.get_image_and_label(i)
    assert lb["cls"].tolist() == [[2.0, start + 1.0], [0.0, -1.0]]  # row 0 is gone; row 1 keeps its id, new has −1
    assert np.allclose(lb["instances"].bboxes, rows[:, 1:])
    assert all(np.array_equal(ds.labels[i][k], before[k]) for k in before)  # the given labels are not touched
    j = next(k for k in range(len(ds)) if k != i)
    assert len(ds.get_image_and_label(j)["cls"]) == len(ds.labels[j]["cls"])  # other images keep theirs


def test_refine_every_bad_keys():
    from yolov5_coteach.config import CoTeachConfig

    for bad in ({"refine_every": 0}, {"refine_every": 1.5}, {"refine_every": True}, {"refine_every": 2,
                                                                                       "refine_start": 0}):
        with pytest.raises(ValueError, match="refine_"):
            CoTeachConfig(**bad)
    with pytest.raises(ValueError, match="needs refine_every"):
        CoTeachConfig(refine_every=None, refine_start=3)
    assert CoTeachConfig(refine_every=2.0, refine_start=4).refine_every == 2
    assert CoTeachConfig().refine_every == 5 and CoTeachConfig(refine_start=3).refine_start == 3  # the default: 5


def test_refine_every_flag_default_and_off(tiny_demo):
    """``--refine-every`` gives the config's default (5) unless set; ``off`` beats a hyp's value (the paper's rows)."""
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import CoTeachConfig, split_overrides

    def cfg(*flags):
        args = get_args_parser().parse_args(["--data", str(tiny_demo), *flags])
        return CoTeachConfig(**split_overrides(resolve_overrides(args))[1])

    assert cfg().refine_every == 5 and cfg("--refine-every", "3").refine_every == 3
    assert cfg("--refine-every", "off").refine_every is None and cfg("--refine-every", "none").refine_every is None
    with pytest.raises(SystemExit):
        get_args_parser().parse_args(["--data", str(tiny_demo), "--refine-every", "0.5"])
    assert cfg().refine_gate == "class" and cfg("--refine-gate", "box").refine_gate == "box"  # class: session 51
    assert cfg("--refine-gate", "none").refine_config().rebox_gate == "none" == RefineConfig().rebox_gate
    assert cfg("--set", "refine_gate=class").refine_gate == "class"
    assert cfg("--refine-gate", "spread").refine_gate == "spread"
    with pytest.raises(ValueError, match="refine_gate"):
        cfg("--set", "refine_gate=peer")
    assert cfg().refine_recall is None and cfg("--refine-recall", "0.5").refine_recall == 0.5
    assert cfg("--set", "refine_recall=0.4").refine_config().rebox_recall == 0.4
    assert cfg("--refine-gate", "class", "--refine-recall", "0.5").refine_config() == RefineConfig(
        rebox_gate="class", rebox_recall=0.5)
    assert cfg("--refine-recall", "off").refine_recall is None
    with pytest.raises(ValueError, match="refine_recall"):
        cfg("--set", "refine_recall=1.5")
    assert cfg().refine_config().add_conf == RefineConfig().add_conf == 0.6  # the add rule's gate, as before the key
    assert cfg("--refine-add", "0.8").refine_config().add_conf == 0.8
    assert cfg("--refine-add", "off").refine_add is None and cfg("--refine-add", "off").refine_config().add_conf is None
    with pytest.raises(ValueError, match="refine_add"):
        cfg("--set", "refine_add=0")
    with pytest.warns(UserWarning, match="review_conf"):  # the review never lists what both see under review_conf
        cfg("--refine-add", "0.3")
    assert cfg("--refine-add", "0.3", "--set", "review_conf=0.3").refine_config().add_conf == 0.3


NEUTRAL = ["mosaic=0.0", "fliplr=0.0", "hsv_h=0.0", "hsv_s=0.0", "hsv_v=0.0", "translate=0.0", "scale=0.0",
           "erasing=0.0", "mixup=0.0"]


def _changing(real):
    """A refinement that changes every image (a 2-epoch pair detects nothing, so the real rules change nothing): the
    real one, then each image's first box takes the next class and a box is added."""
    def refine(review, cfg, offsets=None, floors=None, moved_before=None):
        labels, src, counts = real(review, cfg, offsets, floors, moved_before)
        for k in labels:
            if labels[k]:
                labels[k][0] = [(labels[k][0][0] + 1) % 3, *labels[k][0][1:]]
            labels[k].append([1, 0.5, 0.5, 0.25, 0.25])
            src[k].append(-1)
            counts["added"] += 1
        return labels, src, counts
    return refine


@pytest.mark.slow
@pytest.mark.parametrize("model_cfg", ["yolov5n.yaml", "yolov5n-anchor.yaml"])
def test_refine_every_trains_on_the_pairs_refinement_of_the_given_labels(tiny_demo, tmp_path, monkeypatch, model_cfg):
    """Refinements after epochs 1 and 2 of 3; each reviews the *given* labels, and epoch 3's batches hold exactly the
    last refinement's boxes, each with its source label's box id; with both loss families (the anchor-free head and
    the anchor head with objectness). (On CPU Ultralytics loads in-process, workers 0: the workers' restart is
    tested apart, below.)"""
    from yolov5_coteach import trainer as trainer_mod
    from yolov5_coteach.cli import get_args_parser, main
    from yolov5_coteach.refine import refine_with_sources

    changing = _changing(trainer_mod.refine_with_sources)
    monkeypatch.setattr(trainer_mod, "refine_with_sources", changing)
    seen = []
    pre = trainer_mod.CoTeachTrainer.preprocess_batch

    def spy(self, batch):
        out = pre(self, batch)
        if "box_id" in out:  # train batches (the memory's ids)
            seen.append((self.epoch, list(out["im_file"]), out["batch_idx"].clone(), out["cls"].clone(),
                         out["box_id"].clone()))
        return out

    monkeypatch.setattr(trainer_mod.CoTeachTrainer, "preprocess_batch", spy)
    args = ["--data", str(tiny_demo), "--project", str(tmp_path), "--cfg", model_cfg, "--imgsz", "64",
            "--batch-size", "8", "--device", "cpu", "--workers", "0", "--no-plots", "--noise-rate", "0.3",
            "--ramp-epochs", "1", "--epochs", "3", "--name", "ie", "--refine-every", "1", "--select-memory", "1",
            "--set", "review_conf=0.05", "close_mosaic=0", *NEUTRAL]
    t = main(get_args_parser().parse_args(args))
    reviews = sorted(p.name for p in (t.save_dir / "refine").glob("*.csv"))
    assert reviews == ["review_e1.csv", "review_e2.csv"]
    root = tiny_demo.parent / "demo"
    n_given = sum(len(f.read_text().splitlines()) for f in (root / "labels" / "train").glob("*.txt"))
    last = pd.read_csv(t.save_dir / "refine" / "review_e2.csv")
    assert (last["kind"] == "label").sum() == n_given  # from the given labels, not from the first refinement
    labels, src, counts = changing(last, t.coteach.refine_config())  # the run's gates (class, the default)
    assert t.coteach.refine_gate == "class" and counts["added"] == 16  # the refinement changed labels
    ds = t.train_loader.dataset
    by_key = {str(Path(f).relative_to(root)): f for f in ds.im_files}
    assert {by_key[k] for k in labels} == set(ds.refined)
    for k, rows in labels.items():
        got, ids = ds.refined[by_key[k]]
        assert np.allclose(got, np.array(rows, np.float32).reshape(-1, 5)) and ids.tolist() == src[k]
    ep3 = [s for s in seen if s[0] == 2]
    assert sum(len(s[1]) for s in ep3) == len(ds)  # every image once in epoch 3
    for _, files, bidx, cls, box_id in ep3:
        for b, f in enumerate(files):
            rows, ids = ds.refined.get(f, (None, None))
            if rows is None:
                continue
            m = bidx == b
            want = sorted(zip(rows[:, 0].tolist(), [ds.box_id_start[f] + s if s >= 0 else -1 for s in ids.tolist()]))
            assert sorted(zip(cls[m].view(-1).tolist(), box_id[m].view(-1).tolist())) == want, f
    ck = torch.load(t.save_dir / "weights" / "last.pt", weights_only=False)
    assert set(ck["refined_labels"]) == set(ds.refined)
    y, c = refine_run(t.save_dir / "refine" / "review_e2.csv", tmp_path / "as-dataset")  # the run's data found
    assert c == refine_review(last)[1] and y.is_file()
    assert "refined_labels" not in torch.load(t.best, weights_only=False)


@pytest.mark.slow
def test_persist_gate_reviews_once_before_the_first_refinement(tiny_demo, tmp_path, monkeypatch):
    """``--refine-gate persist``: one review more, ``refine_every`` epochs before the first refinement (nothing
    refined there), and each refinement's gate gets the moves of the review before it."""
    from yolov5_coteach import trainer as trainer_mod
    from yolov5_coteach.cli import get_args_parser, main
    from yolov5_coteach.refine import rebox_candidates

    got = []
    real = trainer_mod.refine_with_sources

    def spy(review, cfg, offsets=None, floors=None, moved_before=None):
        got.append(moved_before)
        return real(review, cfg, offsets, floors, moved_before)

    monkeypatch.setattr(trainer_mod, "refine_with_sources", spy)
    args = ["--data", str(tiny_demo), "--project", str(tmp_path), "--cfg", "yolov5n.yaml", "--imgsz", "64",
            "--batch-size", "8", "--device", "cpu", "--workers", "0", "--no-plots", "--noise-rate", "0.3",
            "--ramp-epochs", "1", "--epochs", "4", "--name", "pg", "--refine-every", "1", "--refine-start", "2",
            "--refine-gate", "persist", "--set", "review_conf=0.05", *NEUTRAL]
    t = main(get_args_parser().parse_args(args))
    d = t.save_dir / "refine"
    assert sorted(p.name for p in d.glob("*.csv")) == ["review_e1.csv", "review_e2.csv", "review_e3.csv"]
    cfg = t.coteach.refine_config()
    assert cfg.rebox_gate == "persist" and len(got) == 2  # refined after epochs 2 and 3, not after the first review
    assert got == [rebox_candidates(pd.read_csv(d / f"review_e{e}.csv"), cfg) for e in (1, 2)]
    from yolov5_coteach.trainer import latest_review

    assert latest_review(d) == d / "review_e3.csv" and latest_review(d, before=3) == d / "review_e2.csv"
    assert latest_review(d, before=1) is None


@pytest.mark.slow
def test_refined_labels_survive_resume(tiny_demo, tmp_path, monkeypatch):
    """Refined after epoch 1, interrupted after epoch 2's save: the resumed run trains epoch 3 on last.pt's refined
    labels (no refinement is due then)."""
    from yolov5_coteach import trainer as trainer_mod
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.trainer import CoTeachTrainer

    monkeypatch.setattr(trainer_mod, "refine_with_sources", _changing(trainer_mod.refine_with_sources))
    args = get_args_parser().parse_args(
        ["--data", str(tiny_demo), "--project", str(tmp_path), "--cfg", "yolov5n.yaml", "--imgsz", "64",
         "--batch-size", "8", "--device", "cpu", "--workers", "0", "--no-plots", "--noise-rate", "0.3",
         "--ramp-epochs", "1", "--epochs", "3", "--name", "rr", "--refine-every", "5", "--set", "review_conf=0.05"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    saves = []

    def interrupt(tr):
        saves.append(tr.epoch)
        if tr.epoch == 1:
            raise KeyboardInterrupt

    t.add_callback("on_model_save", interrupt)
    with pytest.raises(KeyboardInterrupt):
        t.train()
    ck = torch.load(t.last, weights_only=False)
    assert ck["epoch"] == 1 and ck["refined_labels"] and list((t.save_dir / "refine").glob("*.csv"))
    t2 = CoTeachTrainer(overrides={"resume": str(t.last)})
    got = {}
    t2.add_callback("on_train_start", lambda tr: got.update(ds=dict(tr.train_loader.dataset.refined)))
    t2.add_callback("on_train_epoch_start", lambda tr: setattr(tr, "stop", True))
    t2.train()
    assert set(got["ds"]) == set(ck["refined_labels"])
    for f, (rows, src) in ck["refined_labels"].items():
        assert np.array_equal(got["ds"][f][0], rows.numpy()) and np.array_equal(got["ds"][f][1], src.numpy())
    assert [p.name for p in (t.save_dir / "refine").glob("*.csv")] == ["review_e1.csv"]  # none redone on resume


def test_give_refined_restarts_the_loaders_workers(tiny_demo):
    """Loader workers hold a copy of the dataset: labels set in the main process reach them only through
    ``give_refined``'s restart (a GPU run's case; on CPU Ultralytics trains with workers 0)."""
    from types import SimpleNamespace

    from conftest import augment_free_train_set
    from ultralytics.data import build_dataloader

    from yolov5_coteach.trainer import give_refined

    ds = augment_free_train_set(tiny_demo, 8)
    loader = build_dataloader(ds, 8, 2, shuffle=False, rank=-1)
    try:
        assert loader.num_workers == 2
        n = sum(len(lb["cls"]) for lb in ds.labels)
        assert sum(len(b["cls"]) for b in loader) == n  # the workers start (and keep) their copy
        one = {f: (np.array([[1.0, 0.5, 0.5, 0.2, 0.2]], np.float32), np.array([-1])) for f in ds.im_files}
        ds.refined = {k: v for k, v in one.items()}
        assert sum(len(b["cls"]) for b in loader) == n  # set in the main process only: the workers never see it
        give_refined(SimpleNamespace(train_loader=loader), {f: tuple(map(torch.from_numpy, v)) for f, v in one.items()})
        assert sum(len(b["cls"]) for b in loader) == len(ds)  # one box per image now
    finally:
        loader.close()


@pytest.mark.parametrize("rank", [0, 1])
def test_refine_in_run_under_ddp_rank0_reviews_and_every_rank_trains_on_it(monkeypatch, rank):
    """Under DDP only rank 0 builds the review and refines; every rank takes what rank 0 broadcasts."""
    from types import SimpleNamespace

    from yolov5_coteach import trainer as trainer_mod
    from yolov5_coteach.ignore_regions import IgnoreRegionDataset

    ref0 = {"a.jpg": (torch.tensor([[2.0, 0.5, 0.5, 0.2, 0.2]]), torch.tensor([0]))}
    reviewed, shared = [], []
    monkeypatch.setattr(trainer_mod, "RANK", rank)
    monkeypatch.setattr(trainer_mod, "review_and_refine", lambda t: reviewed.append(t) or (ref0, {"reboxed": 1}))
    monkeypatch.setattr(trainer_mod, "from_rank0", lambda obj: shared.append(obj) or ref0)  # rank 0's, on any rank
    ds = IgnoreRegionDataset.__new__(IgnoreRegionDataset)  # only its ``refined`` is used here
    resets = []
    t = SimpleNamespace(train_loader=SimpleNamespace(dataset=ds, reset=lambda: resets.append(1)))
    counts = trainer_mod.refine_in_run(t)
    assert (len(reviewed), counts) == ((1, {"reboxed": 1}) if rank == 0 else (0, None))
    assert shared == [ref0 if rank == 0 else None]  # rank 0 sends its refinement, the others send nothing
    assert t._refined is ref0 and resets == [1]
    assert np.array_equal(ds.refined["a.jpg"][0], np.array([[2.0, 0.5, 0.5, 0.2, 0.2]], np.float32))
