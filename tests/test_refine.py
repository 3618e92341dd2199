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
    labels, counts = refine_review(df, RefineConfig(class_conf=None, add_conf=None))  # the default rule
    assert labels["images/train/a.jpg"] == [[0, 0.52, 0.5, 0.12, 0.2], [0, 0.2, 0.5, 0.2, 0.2]]
    assert labels["images/train/b.jpg"] == [[1, 0.5, 0.5, 0.2, 0.2], [0, 0.8, 0.5, 0.2, 0.2]]
    assert labels["images/train/c.jpg"] == [[0, 0.5, 0.5, 0.2, 0.2], [2, 0.52, 0.5, 0.12, 0.2]]
    assert counts["reboxed"] == 2
    labels, counts = refine_review(df, RefineConfig(class_conf=None, add_conf=None, rebox_to="detection",
                                                     rebox_conf=0.2, rebox_iou=(0.1, 0.6)))
    assert labels["images/train/a.jpg"][0] == [0, 0.5, 0.5, 0.2, 0.2]  # g at 0.15 is under the raised gate
    assert labels["images/train/c.jpg"] == [[0, 0.52, 0.5, 0.12, 0.2], [2, 0.1, 0.5, 0.2, 0.2]]  # 0.2 in, 0.6 out
    assert counts["reboxed"] == 1


def test_bad_input():
    with pytest.raises(ValueError, match="not a review queue"):
        refine_review(pd.DataFrame({"image": ["x.jpg"]}))
    with pytest.raises(ValueError, match="class_conf"):
        RefineConfig(class_conf=1.5)
    with pytest.raises(ValueError, match="rebox_to"):
        RefineConfig(rebox_to="peer")
    with pytest.raises(ValueError, match="rebox_iou"):
        RefineConfig(rebox_iou=(0.7, 0.3))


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
    t = main(get_args_parser().parse_args(args))
    assert t.save_dir == tmp_path / "r-refined1" and t.best.is_file() and t.best_g.is_file()
    refined = tmp_path / "r" / "refined"
    assert yaml.safe_load((t.save_dir / "args.yaml").read_text())["data"] == str(refined / "data.yaml")
    meta = json.loads((refined / "refine.json").read_text())
    assert meta["source"] == str(tmp_path / "r" / "review.csv") and meta["counts"]["images"] == 16
    assert (t.save_dir / "review.csv").is_file()  # the second pair has its own queue: a third round could follow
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
    write_refined(labels, data, tmp_path / "out", counts, RefineConfig())
    got = sorted(p.relative_to(tmp_path / "out" / "labels" / "train") for p in
                 (tmp_path / "out" / "labels" / "train").rglob("*.txt"))
    assert [p.parent.name for p in got] == ["part0", "part0", "part1", "part1"]
    for p in got:
        a = np.loadtxt(tmp_path / "out" / "labels" / "train" / p, ndmin=2)
        b = np.loadtxt(src / "labels" / "train" / p.name, ndmin=2)
        assert a.shape == b.shape and np.allclose(a, b, atol=2e-5)
    meta = json.loads((tmp_path / "out" / "refine.json").read_text())
    assert meta["counts"]["images_not_in_review"] == 0 and meta["counts"]["images"] == 4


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
