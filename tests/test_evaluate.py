"""Evaluation with ignore regions: hand-numbered filtering, then Ultralytics' validator on a tiny dataset."""

import shutil

import pytest
import torch
import yaml

from yolov5_coteach.evaluate import ignore_path_of, kept_predictions, read_ignore_regions


def test_kept_predictions_by_hand():
    pred = torch.tensor([[0.0, 0.0, 10.0, 10.0],     # inside the region, matches nothing -> ignored
                         [0.0, 0.0, 20.0, 10.0],     # only half inside (IoA 0.5 of 200 px^2 = 100) -> ignored
                         [0.0, 0.0, 30.0, 10.0],     # a third inside -> kept (a false positive as usual)
                         [2.0, 2.0, 8.0, 8.0],       # inside, but matches a ground-truth box -> kept
                         [50.0, 50.0, 60.0, 60.0]])  # outside -> kept
    gt = torch.tensor([[2.0, 2.0, 8.0, 8.0]])
    region = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    assert kept_predictions(pred, gt, region).tolist() == [False, False, True, True, True]
    assert kept_predictions(pred, gt, torch.zeros(0, 4)).all()


def test_sidecar_paths_and_bad_lines(tmp_path):
    assert str(ignore_path_of("/d/images/val/a.png")) == "/d/ignore/val/a.txt"
    p = tmp_path / "x.txt"
    p.write_text("0.5 0.5 0.2 0.2\n0.1 0.1\n")
    with pytest.raises(ValueError, match="x.txt:2"):
        read_ignore_regions(p)
    assert read_ignore_regions(tmp_path / "missing.txt").shape == (0, 4)


@pytest.mark.slow
def test_ignore_regions_remove_detections_from_the_metrics(tiny_demo, tmp_path):
    from ultralytics import YOLO

    from yolov5_coteach.evaluate import evaluate

    root = tmp_path / "d"
    shutil.copytree(tiny_demo.parent / "demo", root)
    (root / "ignore" / "val").mkdir(parents=True)
    for im in (root / "images" / "val").glob("*.jpg"):  # the whole image is an ignore region
        (root / "ignore" / "val" / f"{im.stem}.txt").write_text("0.5 0.5 1.0 1.0\n")
    data = tmp_path / "d.yaml"
    data.write_text(yaml.safe_dump({"path": str(root), "train": "images/train", "val": "images/val",
                                    "names": {0: "car", 1: "person", 2: "sign"}}))
    torch.manual_seed(0)
    w = tmp_path / "random.pt"
    m = YOLO("yolov5n.yaml")
    for seq in m.model.model[-1].cv3:  # class bias +3: a random model that detects everywhere
        seq[-1].bias.data.fill_(3.0)
    m.save(w)
    out = evaluate(str(w), str(data), imgsz=64, batch=8, project=str(tmp_path), conf=0.001)
    # a random model's detections match nothing, so inside the all-image regions every one is ignored
    assert out["ignored detections"] > 0, out
    assert 0.0 <= out["mAP50-95 (ignore regions)"] <= 1.0 and 0.0 <= out["mAP50-95"] <= 1.0
