"""benchmarks/why_dropped.py: the review queue joined with the injector's record, by hand on one image."""

import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from why_dropped import analyse  # noqa: E402

HEADER = "kind,image,box,cls,cx,cy,w,h,dropped_f,dropped_g\n"


def make_demo(tmp_path, noisy: str, clean: str, tags: list[str], review: str):
    """One image ``a`` with its noisy and clean label files, its noise record and a run's review queue."""
    root, run = tmp_path / "demo", tmp_path / "run"
    (root / "labels/train").mkdir(parents=True)
    (root / "clean/labels/train").mkdir(parents=True)
    run.mkdir()
    (root / "labels/train/a.txt").write_text(noisy)
    (root / "clean/labels/train/a.txt").write_text(clean)
    (root / "noise.json").write_text(json.dumps({"images": {"a": {"tags": tags, "missed": []}}}))
    (run / "review.csv").write_text(review)
    return run, root


def test_drop_shares_per_tag_and_class(tmp_path):
    # three labels: a clean car, a clean person, a hallucinated person (the injector appends those; no clean twin)
    run, root = make_demo(tmp_path, "0 0.2 0.2 0.2 0.2\n1 0.5 0.5 0.1 0.3\n1 0.7 0.7 0.1 0.3\n",
                          "0 0.2 0.2 0.2 0.2\n1 0.5 0.5 0.1 0.3\n", ["clean", "clean", "halluc"],
                          HEADER + "label,demo/images/train/a.jpg,0,0,0.2,0.2,0.2,0.2,False,False\n"
                          "label,demo/images/train/a.jpg,1,1,0.5,0.5,0.1,0.3,False,True\n"
                          "label,demo/images/train/a.jpg,2,1,0.7,0.7,0.1,0.3,True,False\n")
    out = analyse(run, root)
    assert out["boxes"] == 3
    assert out["by_tag"]["halluc"] == {"n": 1, "dropped_f": 1.0, "dropped_g": 0.0}
    assert out["by_tag"]["clean"] == {"n": 2, "dropped_f": 0.0, "dropped_g": 0.5}
    # either model's drop counts; the clean person went (g), the clean car stayed
    assert out["by_tag_class"] == {"clean": {0: {"n": 1, "dropped_any": 0.0}, 1: {"n": 1, "dropped_any": 1.0}},
                                   "halluc": {1: {"n": 1, "dropped_any": 1.0}}}


def test_relabel_reading_counts_dropped_boxes_both_detections_rename(tmp_path):
    # a wrong-class box (a car labelled person), a clean car, a second wrong-class box (a sign labelled car)
    head = "kind,image,box,cls,cx,cy,w,h,dropped_f,dropped_g,det_cls_f,det_conf_f,det_cls_g,det_conf_g\n"
    run, root = make_demo(
        tmp_path, "1 0.2 0.2 0.2 0.2\n0 0.5 0.5 0.2 0.2\n0 0.8 0.8 0.1 0.1\n0 0.3 0.7 0.1 0.1\n",
        "0 0.2 0.2 0.2 0.2\n0 0.5 0.5 0.2 0.2\n2 0.8 0.8 0.1 0.1\n0 0.3 0.7 0.1 0.1\n",
        ["wrong", "clean", "wrong", "clean"],
        head + "label,a.jpg,0,1,0.2,0.2,0.2,0.2,True,False,0,0.8,0,0.7\n"  # dropped, both say car: the true class
        "label,a.jpg,1,0,0.5,0.5,0.2,0.2,True,True,0,0.9,1,0.9\n"  # dropped, the detections disagree: kept as dropped
        "label,a.jpg,2,0,0.8,0.8,0.1,0.1,True,True,1,0.9,1,0.6\n"  # dropped, both say person: wrong again
        "label,a.jpg,3,0,0.3,0.7,0.1,0.1,False,False,2,0.9,2,0.8\n")  # kept clean car, both say sign
    out = analyse(run, root)["relabel"]
    assert out["by_tag"] == {"clean": 0.0, "wrong": 1.0} and out["wrong_to_true"] == 0.5
    out = analyse(run, root)["class_correct"]  # every box: the kept clean car would be renamed too
    assert out["by_tag"] == {"clean": 0.5, "wrong": 1.0} and out["wrong_to_true"] == 0.5
    assert analyse(run, root, relabel_conf=0.65)["relabel"]["by_tag"]["wrong"] == 0.5  # g's 0.6 is too low


def test_rebox_reading_counts_dropped_boxes_the_pair_would_keep_and_how_close_to_clean(tmp_path):
    # a loose car (its clean twin narrower), a clean car, a hallucinated sign; the review's rebox box where given
    head = "kind,image,box,cls,cx,cy,w,h,dropped_f,dropped_g,rebox_cx,rebox_cy,rebox_w,rebox_h\n"
    run, root = make_demo(
        tmp_path, "0 0.2 0.2 0.4 0.2\n0 0.6 0.6 0.2 0.2\n2 0.8 0.2 0.1 0.1\n",
        "0 0.2 0.2 0.2 0.2\n0 0.6 0.6 0.2 0.2\n", ["loose", "clean", "halluc"],
        head + "label,a.jpg,0,0,0.2,0.2,0.4,0.2,True,False,0.2,0.2,0.25,0.2\n"  # dropped, kept on a tighter box
        "label,a.jpg,1,0,0.6,0.6,0.2,0.2,False,False,0.6,0.6,0.2,0.2\n"  # kept anyway: nothing to rebox
        "label,a.jpg,2,2,0.8,0.2,0.1,0.1,True,True,,,,\n")  # dropped, no agreed detection: stays dropped
    out = analyse(run, root)["rebox"]["by_tag"]
    assert out["clean"] == {"n": 0, "share": 0.0} and out["halluc"] == {"n": 0, "share": 0.0}
    # the loose box: IoU 0.5 with its clean twin as labelled (0.04 / 0.08), 0.8 on the rebox box (0.04 / 0.05)
    assert out["loose"] == {"n": 1, "share": 1.0, "iou_clean_label": 0.5, "iou_clean_rebox": 0.8}


def test_extent_reading_counts_dropped_boxes_both_detections_cover(tmp_path):
    # a wrong-class car (labelled person), a hallucinated sign, a loose car, a clean car; the final pair's detections
    head = "kind,image,box,cls,cx,cy,w,h,dropped_f,dropped_g,det_cls_f,det_conf_f,det_iou_f,det_cls_g,det_conf_g,det_iou_g\n"
    run, root = make_demo(
        tmp_path, "1 0.2 0.2 0.2 0.2\n0 0.5 0.5 0.2 0.2\n0 0.8 0.5 0.1 0.1\n2 0.8 0.2 0.1 0.1\n",
        "0 0.2 0.2 0.2 0.2\n0 0.5 0.5 0.1 0.2\n0 0.8 0.5 0.1 0.1\n", ["wrong", "loose", "clean", "halluc"],
        head + "label,a.jpg,0,1,0.2,0.2,0.2,0.2,True,False,0,0.8,0.9,0,0.6,0.75\n"  # both see a car on it: kept
        "label,a.jpg,1,0,0.5,0.5,0.2,0.2,True,True,0,0.9,0.5,0,0.9,0.55\n"  # loose: not covered at 0.7
        "label,a.jpg,2,0,0.8,0.5,0.1,0.1,False,False,0,0.9,0.9,0,0.9,0.9\n"  # kept by the selection: not counted
        "label,a.jpg,3,2,0.8,0.2,0.1,0.1,True,True,,,,2,0.2,0.8\n")  # hallucinated: f detects nothing there
    out = analyse(run, root)["extent"]
    assert (out["iou"], out["conf"]) == (0.7, 0.5)
    # the wrong-class box: both detections name class 0 against its label 1, so --extent-class other keeps it too
    assert out["by_tag"] == {"clean": {"n": 0, "other": 0, "of_dropped": 0},
                             "halluc": {"n": 0, "other": 0, "of_dropped": 1},
                             "loose": {"n": 0, "other": 0, "of_dropped": 1},
                             "wrong": {"n": 1, "other": 1, "of_dropped": 1}}
    assert analyse(run, root, extent_conf=0.65)["extent"]["by_tag"]["wrong"]["n"] == 0  # g's 0.6 is too low
    loose = analyse(run, root, extent_iou=0.5)["extent"]["by_tag"]["loose"]
    assert loose == {"n": 1, "other": 0, "of_dropped": 1}  # 0.5 / 0.55 cover it at 0.5; both name it as labelled


def test_separability_ranks_each_tag_against_its_class_clean_boxes(tmp_path):
    # cars: two clean, one loose, one hallucinated; one clean person (its class has no noisy box: no entry)
    head = ("kind,image,box,cls,cx,cy,w,h,dropped_f,dropped_g,score_f,score_g,"
            "det_cls_f,det_conf_f,det_iou_f,det_cls_g,det_conf_g,det_iou_g\n")
    run, root = make_demo(
        tmp_path, "0 0.2 0.2 0.2 0.2\n0 0.5 0.5 0.2 0.2\n0 0.8 0.5 0.2 0.1\n1 0.8 0.8 0.1 0.1\n0 0.3 0.8 0.1 0.1\n",
        "0 0.2 0.2 0.2 0.2\n0 0.5 0.5 0.2 0.2\n0 0.8 0.5 0.1 0.1\n1 0.8 0.8 0.1 0.1\n",
        ["clean", "clean", "loose", "clean", "halluc"],
        head + "label,a.jpg,0,0,0.2,0.2,0.2,0.2,False,False,0.2,0.4,0,0.9,0.9,0,0.7,0.8\n"  # score 0.3, conf 0.8, iou .85
        "label,a.jpg,1,0,0.5,0.5,0.2,0.2,False,False,0.5,0.7,0,0.5,0.7,1,0.9,0.7\n"  # score 0.6, conf 0.25, iou 0.7
        "label,a.jpg,2,0,0.8,0.5,0.2,0.1,False,False,0.4,0.6,0,0.8,0.5,0,0.6,0.5\n"  # loose: 0.5, conf 0.7, iou 0.5
        "label,a.jpg,3,1,0.8,0.8,0.1,0.1,False,False,0.1,0.1,1,0.9,0.9,1,0.9,0.9\n"
        "label,a.jpg,4,0,0.3,0.8,0.1,0.1,True,True,0.9,0.9,,,,2,0.4,0.1\n")  # halluc: 0.9, conf 0, iou 0.05
    sep = analyse(run, root)["separability"]
    assert set(sep) == {0}  # the person class has only a clean box
    # the loose car's score 0.5 sits between the clean 0.3 and 0.6, its confidence 0.7 below 0.8 and above 0.25,
    # its IoU 0.5 under both clean boxes' 0.85 and 0.7; the hallucinated car is the most suspect on every reading
    assert sep[0]["loose"] == {"n": 1, "score": 0.5, "low_conf": 0.5, "low_iou": 1.0}
    assert sep[0]["halluc"] == {"n": 1, "score": 1.0, "low_conf": 1.0, "low_iou": 1.0}
    # the queue's order: the peer-score ranks put the loose car (0.5) under a clean one (0.75); the suspect raises it
    # to the top, as both models see a car there (0.8 / 0.6) at IoU 0.5, the largest extent doubt (0.6 * 0.5)
    q = analyse(run, root)["queue"]
    assert q["score_ranks"] == {"auc": 0.833, "first_100": 0.4, "first_300": 0.4, "first_n": 0.5,
                                "by_tag": {"halluc": 1.0, "loose": 0.667}}
    assert q["suspect"] == {"auc": 1.0, "first_100": 0.4, "first_300": 0.4, "first_n": 1.0,
                            "by_tag": {"halluc": 1.0, "loose": 1.0}}


def test_auc_by_hand():
    import doctest

    import why_dropped

    res = doctest.testmod(why_dropped)
    assert res.attempted >= 2 and res.failed == 0
    assert why_dropped.auc([0.1, 0.9], [True, False]) == 0.0  # the noisy box reads the least suspect
    assert math.isnan(why_dropped.auc([0.1, 0.9], [False, False]))  # no noisy box: no reading
