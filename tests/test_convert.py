"""Converters on tiny native-format trees; expected YOLO lines worked out by hand."""

import json

import cv2
import numpy as np
import pytest
import yaml

from yolov5_coteach.convert.acdc import condition_of, convert_acdc
from yolov5_coteach.convert.bdd100k import convert_bdd100k
from yolov5_coteach.convert.coco import load_json
from yolov5_coteach.convert.common import seeded_split, xyxy_to_yolo
from yolov5_coteach.convert.kitti import convert_kitti, kitti_boxes, parse_kitti_line
from yolov5_coteach.convert.mix import make_mix, mix_plan
from yolov5_coteach.convert.common import ConversionStats
from yolov5_coteach.noise_report import classify_image, noise_report

KITTI_CAR = "Car 0.00 0 -1.58 100.00 20.00 150.00 40.00 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"


def img(path, w, h):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.zeros((h, w, 3), np.uint8))
    return path


@pytest.mark.parametrize(
    "box, wh, expected",
    [
        ((100, 20, 150, 40), (200, 50), (0.625, 0.6, 0.25, 0.4)),  # cx=125/200, cy=30/50, w=50/200, h=20/50
        ((-10, 20, 110, 60), (200, 100), (0.275, 0.4, 0.55, 0.4)),  # clipped to x 0..110
        ((150, 10, 250, 30), (200, 100), (0.875, 0.2, 0.25, 0.2)),  # clipped to x 150..200
        ((10, 10, 10.5, 30), (200, 100), None),  # 0.5 px wide: degenerate
        ((300, 10, 400, 30), (200, 100), None),  # entirely outside
    ],
)
def test_xyxy_to_yolo(box, wh, expected):
    out = xyxy_to_yolo(*box, *wh)
    assert out == (pytest.approx(expected) if expected else None)


def test_parse_kitti_line_and_errors():
    assert parse_kitti_line(KITTI_CAR) == ("Car", 100.0, 20.0, 150.0, 40.0)
    with pytest.raises(ValueError, match=r"label_2/000004.txt:7: expected 15 fields, got 8"):
        parse_kitti_line("Car 0 0 0 1 2 3 4", "label_2/000004.txt:7")


def test_kitti_boxes_drop_vague_and_report_unknown():
    stats = ConversionStats()
    lines = [KITTI_CAR, "DontCare -1 -1 -10 0 0 10 10 -1 -1 -1 -1000 -1000 -1000 -10",
             "Misc 0 0 0 1 1 20 20 1 1 1 1 1 1 1", "Horse 0 0 0 1 1 20 20 1 1 1 1 1 1 1", "Van 0 0"]
    boxes = kitti_boxes(lines, 200, 50, "label_2/x.txt", stats)
    assert boxes == [(0, pytest.approx(0.625), pytest.approx(0.6), pytest.approx(0.25), pytest.approx(0.4))]
    assert stats.dropped["vague class DontCare"] == 1 and stats.dropped["vague class Misc"] == 1
    assert any("label_2/x.txt:4: unknown class 'Horse'" in p for p in stats.problems)
    assert any("label_2/x.txt:5: expected 15 fields, got 3" in p for p in stats.problems)


def test_convert_kitti_tree(tmp_path):
    src = tmp_path / "kitti" / "training"
    for i in range(10):
        img(src / "image_2" / f"{i:06d}.png", 200, 50)
        (src / "label_2").mkdir(parents=True, exist_ok=True)
        (src / "label_2" / f"{i:06d}.txt").write_text(KITTI_CAR + "\n")
    (src / "label_2" / "000010.txt").write_text(KITTI_CAR + "\n")  # its image is missing
    w = convert_kitti(tmp_path / "kitti", tmp_path / "out", val_fraction=0.2, seed=0)
    assert w.stats.images == {"train": 8, "val": 2} and w.stats.dropped["missing image"] == 1
    line = (tmp_path / "out" / "labels" / "train").glob("*.txt").__next__().read_text()
    assert line == "0 0.625000 0.600000 0.250000 0.400000\n"
    data = yaml.safe_load((tmp_path / "out" / "data.yaml").read_text())
    assert data["names"][0] == "Car" and len(data["names"]) == 7 and 3 in data["prompts"]
    assert (tmp_path / "out" / "images" / "train").iterdir().__next__().is_symlink()  # linked, not copied


def test_seeded_split_is_stable():
    a = seeded_split([str(i) for i in range(100)], 0.2, 0)
    b = seeded_split([str(i) for i in reversed(range(100))], 0.2, 0)
    assert a == b and len(a[1]) == 20 and not (a[0] & a[1])


def test_convert_bdd100k_tree(tmp_path):
    src = tmp_path / "bdd"
    for split in ("train", "val"):
        img(src / "images" / "100k" / split / f"{split}a.jpg", 1280, 720)
        frames = [{"name": f"{split}a.jpg", "attributes": {"weather": "rainy"},
                   "labels": [{"category": "car", "box2d": {"x1": 0, "y1": 0, "x2": 640, "y2": 360}},
                              {"category": "person", "box2d": {"x1": 640, "y1": 360, "x2": 1280, "y2": 720}},
                              {"category": "lane", "poly2d": []},
                              {"category": "drivable area", "box2d": {"x1": 0, "y1": 0, "x2": 5, "y2": 5}}]},
                  {"name": "missing.jpg", "labels": []}]
        p = src / "labels" / "det_20" / f"det_{split}.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(frames))
    w = convert_bdd100k(src, tmp_path / "out")
    # BDD corners are inclusive pixels (the toolkit's width = x2 - x1 + 1): car x 0..641, y 0..361 ->
    # cx 320.5/1280 = 0.250391, cy 180.5/720 = 0.250694, w 641/1280 = 0.500781, h 361/720 = 0.501389;
    # old name 'person' -> pedestrian (0), x 640..1281 clipped to 1280
    assert (tmp_path / "out/labels/train/traina.txt").read_text() == (
        "2 0.250391 0.250694 0.500781 0.501389\n0 0.750000 0.750000 0.500000 0.500000\n")
    assert w.stats.dropped["missing image"] == 2
    assert json.loads((tmp_path / "out/meta.json").read_text())["train/traina"]["weather"] == "rainy"


def test_malformed_json_names_file_and_line(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"images": [\n  {"id": 1,,}\n]}')
    with pytest.raises(ValueError, match=r"bad.json:2:\d+: malformed JSON"):
        load_json(p)


def test_convert_acdc_tree(tmp_path):
    src = tmp_path / "acdc"
    im = img(src / "rgb_anon" / "fog" / "train" / "GOPR0475" / "GOPR0475_frame_000041_rgb_anon.png", 192, 108)
    coco = {"images": [{"id": 1, "file_name": "GOPR0475_frame_000041_rgb_anon.png", "width": 192, "height": 108}],
            "categories": [{"id": 26, "name": "car"}, {"id": 24, "name": "person"}, {"id": 7, "name": "road"}],
            "annotations": [{"image_id": 1, "category_id": 26, "bbox": [0, 0, 96, 54]},
                            {"image_id": 1, "category_id": 24, "bbox": [96, 54, 48, 27], "iscrowd": 1},
                            {"image_id": 1, "category_id": 7, "bbox": [0, 0, 10, 10]}]}
    p = src / "gt_detection" / "instancesonly_fog_train_gt_detection.json"
    p.parent.mkdir(parents=True)
    p.write_text(json.dumps(coco))
    w = convert_acdc(src, tmp_path / "out")
    assert (tmp_path / "out/labels/train" / f"{im.stem}.txt").read_text() == "2 0.250000 0.250000 0.500000 0.500000\n"
    assert w.stats.ignored["crowd"] == 1 and w.stats.dropped["class road"] == 1  # a crowd is an ignore region
    assert (tmp_path / "out/ignore/train" / f"{im.stem}.txt").read_text() == "0.625000 0.625000 0.250000 0.250000\n"
    assert json.loads((tmp_path / "out/meta.json").read_text())[f"train/{im.stem}"]["condition"] == "fog"
    assert condition_of("x/night/val/a.png") == "night" and condition_of("snowy") is None


def test_mix_plan_nested_and_seeded():
    stems = [f"{i:03d}" for i in range(100)]
    p60, p70 = mix_plan(stems, 0.6, seed=1), mix_plan(stems, 0.7, seed=1)
    assert len(p60) == 60 and len(p70) == 70 and set(p60) <= set(p70)
    g5, g10 = mix_plan(stems, 1.0, 0.05, seed=1), mix_plan(stems, 1.0, 0.10, seed=1)
    gt5 = {s for s, v in g5.items() if v == "gt"}
    gt10 = {s for s, v in g10.items() if v == "gt"}
    assert len(gt5) == 5 and len(gt10) == 10 and gt5 <= gt10 and len(g10) == 100
    assert mix_plan(stems, 0.6, seed=2) != p60
    with pytest.raises(ValueError, match="--fraction"):
        mix_plan(stems, 0.0)


def test_make_mix_links_and_mixes_labels(tmp_path):
    for root, lab in (("p", "0 0.5 0.5 0.1 0.1\n"), ("g", "1 0.5 0.5 0.2 0.2\n")):
        for split in ("train", "val"):
            for i in range(10):
                img(tmp_path / root / "images" / split / f"{i}.png", 8, 8)
                (tmp_path / root / "labels" / split).mkdir(parents=True, exist_ok=True)
                (tmp_path / root / "labels" / split / f"{i}.txt").write_text(lab)
    y = make_mix(tmp_path / "p", tmp_path / "g", tmp_path / "m", fraction=0.5, gt_fraction=0.2, seed=0, names={0: "a", 1: "b"})
    labs = [f.read_text() for f in (tmp_path / "m" / "labels" / "train").glob("*.txt")]
    assert len(labs) == 5 and labs.count("1 0.5 0.5 0.2 0.2\n") == 2
    assert all(f.read_text().startswith("1 ") for f in (tmp_path / "m" / "labels" / "val").glob("*.txt"))
    assert yaml.safe_load(y.read_text())["mix"]["n_gt"] == 2


def test_noise_report_kinds(tmp_path):
    gt = [(0, 0.5, 0.5, 0.2, 0.2), (1, 0.2, 0.2, 0.1, 0.1), (0, 0.8, 0.8, 0.1, 0.1)]
    pseudo = [(0, 0.5, 0.5, 0.2, 0.2),  # tight
              (0, 0.2, 0.2, 0.1, 0.1),  # right place, wrong class
              (1, 0.05, 0.9, 0.05, 0.05),  # nothing there: hallucinated
              (0, 0.81, 0.8, 0.12, 0.1)]  # IoU = 0.09*0.1-ish overlap: 0.09/(0.012+0.01-0.009)... loose
    kinds, missed = classify_image(pseudo, gt)
    # last box: x 0.75..0.87 vs 0.75..0.85 -> inter 0.10*0.10=0.010, union 0.012+0.010-0.010=0.012 -> IoU 0.833: tight
    assert kinds == ["tight", "wrong_class", "hallucinated", "tight"] and missed == []
    (tmp_path / "p").mkdir()
    (tmp_path / "g").mkdir()
    (tmp_path / "p" / "a.txt").write_text("".join(f"{c} {x} {y} {w} {h}\n" for c, x, y, w, h in pseudo[:3]))
    (tmp_path / "g" / "a.txt").write_text("".join(f"{c} {x} {y} {w} {h}\n" for c, x, y, w, h in gt))
    rep = noise_report(tmp_path / "p", tmp_path / "g")
    # 3 pseudo boxes: 1 tight, 1 wrong class, 1 hallucinated -> noise 2/3; GT box 2 missed -> 1/3
    assert rep["suggested_noise_rate"] == pytest.approx(0.667, abs=1e-3)
    assert rep["missed_share"] == pytest.approx(1 / 3)


def test_converted_kitti_trains(tmp_path):
    # a converted tree is a dataset train_coteach accepts (one tiny epoch)
    from yolov5_coteach.cli import get_args_parser, main

    src = tmp_path / "kitti" / "training"
    for i in range(6):
        img(src / "image_2" / f"{i:06d}.png", 128, 64)
        (src / "label_2").mkdir(parents=True, exist_ok=True)
        (src / "label_2" / f"{i:06d}.txt").write_text("Car 0 0 0 10 10 60 40 1 1 1 1 1 1 1\n")
    convert_kitti(tmp_path / "kitti", tmp_path / "ky", val_fraction=0.34, seed=0)
    t = main(get_args_parser().parse_args(
        ["--data", str(tmp_path / "ky" / "data.yaml"), "--cfg", "yolov5n.yaml", "--imgsz", "64", "--epochs", "1",
         "--batch-size", "4", "--device", "cpu", "--workers", "0", "--no-plots", "--project", str(tmp_path / "runs")]))
    assert t.best.is_file()


def test_kitti_dontcare_becomes_an_ignore_region(tmp_path):
    src = tmp_path / "kitti" / "training"
    img(src / "image_2" / "000000.png", 200, 50)
    (src / "label_2").mkdir(parents=True)
    (src / "label_2" / "000000.txt").write_text(KITTI_CAR + "\nDontCare -1 -1 -10 0.00 10.00 20.00 30.00 -1 -1 -1 "
                                                "-1000 -1000 -1000 -10\n")
    w = convert_kitti(tmp_path / "kitti", tmp_path / "out", val_fraction=0.0)
    # DontCare x 0..20, y 10..30 of 200x50: cx 0.05, cy 0.4, w 0.1, h 0.4; not a label (before: dropped, so its
    # far-away objects were counted as false positives)
    assert (tmp_path / "out/labels/train/000000.txt").read_text() == "0 0.625000 0.600000 0.250000 0.400000\n"
    assert (tmp_path / "out/ignore/train/000000.txt").read_text() == "0.050000 0.400000 0.100000 0.400000\n"
    assert w.stats.ignored["DontCare"] == 1


def test_bdd100k_ignore_classes_crowd_aliases_and_separate_roots(tmp_path):
    """Layout as the official archives unpack (bdd100k_images_100k.zip -> bdd100k/images/100k/{train,val};
    bdd100k_det_20_labels_trainval.zip -> bdd100k/labels/det_20/det_{train,val}.json), in two separate roots."""
    ims, labs = tmp_path / "images_zip" / "bdd100k", tmp_path / "labels_zip" / "bdd100k"
    for split in ("train", "val"):
        img(ims / "images" / "100k" / split / f"{split}a.jpg", 1280, 720)
        frames = [{"name": f"{split}a.jpg", "labels": [
            {"category": "caravan", "box2d": {"x1": 0, "y1": 0, "x2": 127, "y2": 71}},
            {"category": "other person", "box2d": {"x1": 200, "y1": 0, "x2": 327, "y2": 71}},
            {"category": "trailer", "box2d": {"x1": 400, "y1": 0, "x2": 527, "y2": 71}},
            {"category": "car", "attributes": {"crowd": True}, "box2d": {"x1": 600, "y1": 0, "x2": 727, "y2": 71}}]}]
        p = labs / "labels" / "det_20" / f"det_{split}.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(frames))
    w = convert_bdd100k(None, tmp_path / "out", images=ims / "images", labels=labs / "labels")
    # caravan -> car (2): x 0..128, y 0..72: cx 0.05, cy 0.05, w 0.1, h 0.1
    assert (tmp_path / "out/labels/train/traina.txt").read_text() == "2 0.050000 0.050000 0.100000 0.100000\n"
    ign = (tmp_path / "out/ignore/train/traina.txt").read_text().splitlines()
    assert len(ign) == 3 and ign[0].startswith("0.206250 0.050000")  # other person x 200..328: cx 264/1280
    assert w.stats.ignored == {"other person": 2, "trailer": 2, "crowd": 2}
    with pytest.raises(ValueError, match="--images and --labels"):
        convert_bdd100k(None, tmp_path / "o2", images=ims)


def _acdc_fixture(src):
    """The official ACDC layout (its gt_detection_trainval.zip and gt_detection_trainval_ref.zip unpacked in one
    folder, rgb_anon_trainvaltest.zip beside): combined and per-condition annotation files that list the same images,
    and the clear-weather reference files."""
    def coco(names, cat="car"):
        return {"images": [{"id": i, "file_name": n, "width": 192, "height": 108} for i, n in enumerate(names)],
                "categories": [{"id": 26, "name": cat}],
                "annotations": [{"image_id": i, "category_id": 26, "bbox": [0, 0, 96, 54]} for i in range(len(names))]}

    det = src / "gt_detection"
    files = {"train": {"fog": ["fog/train/GOPR0475/GOPR0475_frame_000041_rgb_anon.png"],
                       "night": ["night/train/GOPR0351/GOPR0351_frame_000159_rgb_anon.png"]},
             "val": {"fog": ["fog/val/GOPR0476/GOPR0476_frame_000854_rgb_anon.png"],
                     "snow": ["snow/val/GOPR0122/GOPR0122_frame_000651_rgb_anon.png"]}}
    for split, conds in files.items():
        every = [n for ns in conds.values() for n in ns]
        for n in every:
            img(src / "rgb_anon" / n, 192, 108)
        (det).mkdir(parents=True, exist_ok=True)
        (det / f"instancesonly_{split}_gt_detection.json").write_text(json.dumps(coco(every)))
        for cond, ns in conds.items():
            (det / cond).mkdir(exist_ok=True)
            (det / cond / f"instancesonly_{cond}_{split}_gt_detection.json").write_text(json.dumps(coco(ns)))
        ref = [n.replace(f"/{split}/", f"/{split}_ref/").replace("_rgb_anon", "_rgb_ref_anon") for n in every]
        for n in ref:
            img(src / "rgb_anon" / n, 192, 108)
        (det / f"instancesonly_{split}_gt_ref_detection.json").write_text(json.dumps(coco(ref)))


def test_acdc_official_layout_each_image_once_no_reference_images(tmp_path):
    from yolov5_coteach.convert.acdc import annotation_files

    _acdc_fixture(tmp_path / "acdc")
    det = tmp_path / "acdc" / "gt_detection"
    assert [(s, p.name) for s, p in annotation_files(det)] == [
        ("train", "instancesonly_train_gt_detection.json"), ("val", "instancesonly_val_gt_detection.json")]
    w = convert_acdc(tmp_path / "acdc", tmp_path / "out")
    # before: every JSON was read, so each image twice, and the reference images joined train and val
    assert dict(w.stats.images) == {"train": 2, "val": 2} and w.stats.boxes["car"] == 4
    assert not any("ref" in p.name for p in (tmp_path / "out/images").rglob("*.png"))
    assert w.stats.groups == {"train/fog": 1, "train/night": 1, "val/fog": 1, "val/snow": 1}  # per condition
    # the per-condition files alone (no combined file) give the same set
    for p in det.glob("instancesonly_*_gt_detection.json"):
        p.unlink()
    assert dict(convert_acdc(tmp_path / "acdc", tmp_path / "out2").stats.images) == {"train": 2, "val": 2}
    # --with-ref: the reference images as their own splits, never mixed into train/val
    w = convert_acdc(tmp_path / "acdc", tmp_path / "out3", with_ref=True)
    assert dict(w.stats.images) == {"train": 2, "train_ref": 2, "val": 2, "val_ref": 2}
    data = yaml.safe_load((tmp_path / "out3" / "data.yaml").read_text())
    assert data["train"] == "images/train" and data["val_ref"] == "images/val_ref"


# KITTI object detection (data_object_image_2.zip + data_object_label_2.zip, devkit_object readme): images are
# training/image_2/NNNNNN.png and labels training/label_2/NNNNNN.txt, and the camera images come in several sizes
# (the raw recordings were rectified per calibration day): 1242x375, 1241x376, 1224x370 and 1238x374 all occur.
KITTI_SIZES = [(1242, 375), (1241, 376), (1224, 370), (1238, 374)]


def test_kitti_several_image_sizes_each_normalised_by_its_own(tmp_path):
    src = tmp_path / "kitti" / "training"
    (src / "label_2").mkdir(parents=True)
    box = "Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01"
    for i, (w, h) in enumerate(KITTI_SIZES):
        img(src / "image_2" / f"{i:06d}.png", w, h)
        (src / "label_2" / f"{i:06d}.txt").write_text(box + "\n")
    convert_kitti(tmp_path / "kitti", tmp_path / "out", val_fraction=0.0)
    for i, (w, h) in enumerate(KITTI_SIZES):
        c, cx, cy, bw, bh = (float(x) for x in (tmp_path / f"out/labels/train/{i:06d}.txt").read_text().split())
        assert c == 3  # Pedestrian
        assert cx == pytest.approx((712.40 + 810.73) / 2 / w, abs=1e-6) and bw == pytest.approx(98.33 / w, abs=1e-6)
        assert cy == pytest.approx((143.00 + 307.92) / 2 / h, abs=1e-6) and bh == pytest.approx(164.92 / h, abs=1e-6)
