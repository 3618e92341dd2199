"""The review queue: one row per train box in the label files' own coordinates, unlabelled detections, the sheet."""

import copy

import numpy as np
import pytest
import torch

from yolov5_coteach.review import build_review, contact_sheet, rank01

pytestmark = pytest.mark.slow


def test_rank01_by_hand():
    assert rank01(np.array([0.3, np.nan, 0.1, 0.2])).tolist() == [2 / 3, 1.0, 0.0, 1 / 3]


def test_review_queue_after_a_run(coteach_run, tiny_demo, tmp_path):
    import pandas as pd

    t = coteach_run
    df = pd.read_csv(t.save_dir / "review.csv")  # written at the end of every pair's run
    labels = df[df.kind == "label"]
    root = tiny_demo.parent / "demo"
    files = sorted((root / "labels" / "train").glob("*.txt"))
    n_boxes = sum(len([ln for ln in f.read_text().splitlines() if ln.strip()]) for f in files)
    assert len(labels) == n_boxes  # every train box, once
    assert labels["image"].str.startswith("images/train/").all()  # relative to the dataset root
    for _, r in labels.head(10).iterrows():  # the label files' own coordinates
        lines = (root / "labels" / "train" / (r["image"].split("/")[-1][:-4] + ".txt")).read_text().splitlines()
        c, cx, cy, w, h = (float(x) for x in lines[int(r["box"])].split())
        assert int(r["cls"]) == int(c) and abs(r["cx"] - cx) < 2e-3 and abs(r["w"] - w) < 2e-3
    assert list(df["suspect"]) == sorted(df["suspect"], reverse=True)
    # the agree gate's suggested fix: a weight in [0, 1] for every box; where it is 0 the fix is the label itself
    assert labels["fix_weight"].between(0, 1).all()
    still = labels[labels.fix_weight == 0]
    assert np.allclose(still[["fix_cx", "fix_cy", "fix_w", "fix_h"]].values, still[["cx", "cy", "w", "h"]].values,
                       atol=2e-5)
    # models that see an object everywhere: confident detections no label covers are listed as unlabelled
    t = copy.copy(t)  # the run is shared with other tests: change a copy of its EMA only
    t.ema = copy.deepcopy(t.ema)
    for seq in t.ema.ema.model_f.model[-1].cv3:
        seq[-1].bias.data.fill_(6.0)
    t.ema.ema.model_g = copy.deepcopy(t.ema.ema.model_f)  # and agree with each other box for box
    out = build_review(t, tmp_path / "r.csv", conf=0.5)
    df2 = pd.read_csv(out)
    un = df2[df2.kind == "unlabelled"]
    assert len(un) > 0 and (un[["det_conf_f", "det_conf_g"]] >= 0.5).all().all()
    sheet = contact_sheet(out, root, tmp_path / "sheet.jpg", top=12)
    assert sheet.is_file() and sheet.stat().st_size > 0


def test_suggested_fix_by_hand():
    import torch

    from yolov5_coteach.review import suggested_fix

    t = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    both = {"f": torch.tensor([[0.0, 0.0, 8.0, 10.0]]), "g": torch.tensor([[0.0, 0.0, 8.0, 10.0]])}
    fix, w = suggested_fix(t, both, margin=0.2)  # IoU 1.0 with each other, 0.8 with the label: gap 0.2, full weight
    assert float(w) == pytest.approx(1.0, abs=1e-4) and torch.allclose(fix, both["f"], atol=1e-3)
    fix, w = suggested_fix(t, both, margin=0.4)  # half the margin reached: halfway to their mean box
    assert float(w) == pytest.approx(0.5, abs=1e-4) and torch.allclose(fix, torch.tensor([[0.0, 0.0, 9.0, 10.0]]))
    fit = {"f": t.clone(), "g": torch.tensor([[0.0, 0.0, 8.0, 10.0]])}  # f fits the label: it stays
    assert float(suggested_fix(t, fit, 0.2)[1]) == 0.0 and torch.equal(suggested_fix(t, fit, 0.2)[0], t)
    assert float(suggested_fix(t, {"f": both["f"]}, 0.2)[1]) == 0.0  # g does not see the labelled class


def test_drop_verdicts_follow_the_selection_balance():
    from yolov5_coteach.review import drop_verdicts

    # class 1 (hard, clean) has the larger scores; class 0 two outliers (9, 9.5 against 1, 1.1). Rate 0.25 of 8.
    s = np.array([1.0, 1.1, 9.0, 9.5, 10.0, 10.5, 11.0, 11.5])
    c = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    assert drop_verdicts(s, c, 0.25).nonzero()[0].tolist() == [6, 7]  # above 10.625, the global 75 % quantile
    assert drop_verdicts(s, c, 0.25, "class").nonzero()[0].tolist() == [3, 7]  # above 9.125 / 11.125 per class
    # over the class medians (torch's lower middle value: 1.1 and 10.5) both outliers stand out (8.2, 8.6 against
    # at most 1.1): no quota per class
    assert drop_verdicts(s, c, 0.25, "median").nonzero()[0].tolist() == [2, 3]
    assert not drop_verdicts(s, c, 0.0).any()
    s[3] = np.nan  # no positive: never dropped, and out of the medians and the quantile
    assert drop_verdicts(s, c, 0.25, "median").nonzero()[0].tolist() == [2, 7]


def test_review_verdicts_follow_the_class_rates(coteach_run, tmp_path, monkeypatch):
    """With ``class_rates`` the review's drops are scaled per class as in training: a class at share 0 has no drop
    left, the others keep theirs."""
    import pandas as pd

    crit = coteach_run.model.criterion
    base = pd.read_csv(build_review(coteach_run, tmp_path / "a.csv"))
    base = base[base.kind == "label"]
    by_cls = base.groupby("cls")["dropped_f"].sum()
    gone = int(by_cls.idxmax())  # the class with the most drops
    assert by_cls[gone] > 0
    scales = torch.ones(len(coteach_run.data["names"]))
    scales[gone] = 0.0
    monkeypatch.setattr(crit, "class_scales", scales, raising=False)  # restored for the other tests
    df = pd.read_csv(build_review(coteach_run, tmp_path / "b.csv"))
    df = df[df.kind == "label"]
    assert not df[df.cls == gone][["dropped_f", "dropped_g"]].any().any()
    key = ["image", "box"]
    both = df.merge(base, on=key, suffixes=("", "_base"))
    assert len(both) == len(base)
    rest = both[both.cls != gone]
    assert (rest["dropped_f"] == rest["dropped_f_base"]).all() and (rest["dropped_g"] == rest["dropped_g_base"]).all()
