"""OWLv2 labeller: pure functions with hand numbers, the model path on a tiny saved OWLv2, the dataset job."""

import argparse
import json

import cv2
import numpy as np
import pytest
import torch
import yaml

from yolov5_coteach.label_dataset import get_args_parser, label_dataset, parse_shard
from yolov5_coteach.labeller import (
    LabellerConfig,
    OwlLabeller,
    aggregate_class_scores,
    boxes_to_pixels,
    class_prompts,
    map_back,
    select_pseudo,
    to_yolo_lines,
    tta_views,
    weighted_box_fusion,
)

NAMES = {0: "car", 1: "person", 2: "sign"}


def test_class_prompts_default_template_and_checks():
    assert class_prompts({0: "traffic_light"}) == {0: ["a photo of a traffic light"]}
    assert class_prompts({0: "a", 1: "b"}, {1: "a bee"}) == {0: ["a photo of a a"], 1: ["a bee"]}
    with pytest.raises(ValueError, match="class ids \\[5\\]"):
        class_prompts({0: "a"}, {5: ["x"]})


def test_aggregate_max_and_mean():
    # logits of 4 prompts, 2 per class. max: the max logit (= the max of the sigmoids); mean: the OWL reference's
    # template ensemble, logits averaged BEFORE the sigmoid: class 0 (-2 + 2) / 2 = 0 -> sigmoid 0.5, whereas the
    # mean of the sigmoids would be (0.119 + 0.881) / 2 = 0.5 too; class 1 (-1 + 3) / 2 = 1 -> 0.731, not
    # (0.269 + 0.953) / 2 = 0.611 (issue 11, fix 3)
    lg = torch.tensor([[-2.0, 2.0, -1.0, 3.0]])
    qc = torch.tensor([0, 0, 1, 1])
    assert torch.allclose(aggregate_class_scores(lg, qc, 2, "max"), torch.tensor([[2.0, 3.0]]))
    mean = aggregate_class_scores(lg, qc, 2, "mean").sigmoid()
    assert torch.allclose(mean, torch.tensor([[0.5, 0.7311]]), atol=1e-4)
    assert not torch.allclose(mean[0, 1], lg[0, 2:].sigmoid().mean(), atol=1e-2)


def test_boxes_to_pixels_non_square():
    # 200x100 image padded to a 200x200 square; a box centred at (0.5, 0.25) of the square, 0.2x0.1 of it:
    # x 0.4..0.6 * 200 = 80..120, y 0.2..0.3 * 200 = 40..60 (NOT * 100: the square side is max(w, h))
    px = lambda b, w, h: boxes_to_pixels(torch.tensor([b]), w, h)  # noqa: E731
    assert torch.allclose(px([0.5, 0.25, 0.2, 0.1], 200, 100), torch.tensor([[80.0, 40.0, 120.0, 60.0]]))
    # tall image 100x200: x uses the same side 200
    assert torch.allclose(px([0.25, 0.5, 0.1, 0.2], 100, 200), torch.tensor([[40.0, 80.0, 60.0, 120.0]]))
    # a box in the padding is clipped to the image (here to zero height)
    assert torch.allclose(px([0.5, 0.8, 0.2, 0.1], 200, 100), torch.tensor([[80.0, 100.0, 120.0, 100.0]]))


def test_select_pseudo_threshold_nms_degenerate():
    boxes = torch.tensor([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60], [20, 20, 20.5, 30], [70, 70, 80, 80.0]])
    scores = torch.tensor([[0.9, 0.0], [0.8, 0.1], [0.1, 0.35], [0.9, 0.0], [0.25, 0.1]])
    b, s, c = select_pseudo(boxes, scores, torch.tensor([0.3, 0.3]), iou=0.5)
    # box 1 suppressed by box 0 (IoU 0.68, same class); box 3 degenerate (0.5 px); box 4 below 0.3
    assert b.tolist() == [[0, 0, 10, 10], [50, 50, 60, 60]] and c.tolist() == [0, 1]  # sorted by score 0.9, 0.35
    b, _, _ = select_pseudo(boxes, scores, torch.tensor([0.3, 0.5]), iou=0.5)  # per-class threshold for class 1
    assert b.tolist() == [[0, 0, 10, 10]]


def test_weighted_box_fusion_hand_numbers():
    b = torch.tensor([[0.0, 0.0, 10.0, 10.0], [1.0, 1.0, 11.0, 11.0]])
    fb, fs, fc = weighted_box_fusion(b, torch.tensor([0.9, 0.3]), torch.tensor([0, 0]), 0.5)
    # (0.9*0 + 0.3*1) / 1.2 = 0.25 ; (0.9*10 + 0.3*11) / 1.2 = 10.25 ; score mean 0.6
    assert torch.allclose(fb, torch.tensor([[0.25, 0.25, 10.25, 10.25]])) and torch.allclose(fs, torch.tensor([0.6]))


def test_tta_flip_and_zoom_map_back():
    img = np.zeros((100, 250, 3), np.uint8)
    views = tta_views(img, ("flip", "zoom"))
    assert [v[0].shape[:2] for v in views] == [(100, 250), (100, 250), (100, 100), (100, 100), (100, 100)]
    assert [v[1] for v in views[2:]] == [(False, 0, 0), (False, 75, 0), (False, 150, 0)]  # ceil(250/100)=3 crops
    box = torch.tensor([[10.0, 20.0, 40.0, 60.0]])
    assert map_back(box, 250, (True, 0, 0)).tolist() == [[210.0, 20.0, 240.0, 60.0]]  # x1' = W - x2, x2' = W - x1
    assert map_back(box, 100, (False, 75, 0)).tolist() == [[85.0, 20.0, 115.0, 60.0]]


def test_to_yolo_lines():
    assert to_yolo_lines(torch.tensor([[80.0, 40.0, 120.0, 60.0]]), torch.tensor([2]), 200, 100) == \
        "2 0.500000 0.500000 0.200000 0.200000\n"


def test_parse_shard():
    assert parse_shard("1/4") == (1, 4) and parse_shard(None) == (0, 1)
    with pytest.raises(ValueError):
        parse_shard("4/4")


@pytest.fixture(scope="module")
def labeller(tiny_owlv2):
    return OwlLabeller(LabellerConfig(model=str(tiny_owlv2), prompts=class_prompts(NAMES, {1: ["a person", "a man"]})),
                       NAMES)


def test_matches_transformers_post_processing(labeller, tiny_owlv2):
    # our decomposed, cached-text path gives the boxes and scores of the plain transformers path (non-square image)
    from transformers import Owlv2ForObjectDetection, Owlv2Processor

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (30, 50, 3), dtype=np.uint8)
    model = Owlv2ForObjectDetection.from_pretrained(tiny_owlv2).eval()
    proc = Owlv2Processor.from_pretrained(tiny_owlv2)
    texts = ["a photo of a car", "a person", "a man", "a photo of a sign"]
    with torch.no_grad():
        out = model(**proc(text=[texts], images=[img], return_tensors="pt", truncation=True))
    ref = proc.post_process_grounded_object_detection(out, threshold=0.0, target_sizes=[(30, 50)])[0]
    boxes, scores, _ = labeller.predict_raw([img])[0]
    ref_boxes = ref["boxes"].clone()
    ref_boxes[:, [0, 2]] = ref_boxes[:, [0, 2]].clamp(0, 50)
    ref_boxes[:, [1, 3]] = ref_boxes[:, [1, 3]].clamp(0, 30)
    assert torch.allclose(boxes, ref_boxes, atol=1e-3)
    probs = out.logits[0].sigmoid()  # (P, 4 prompts) -> classes: car, max(person, man), sign
    expect = torch.stack([probs[:, 0], probs[:, 1:3].max(-1).values, probs[:, 3]], -1)
    assert torch.allclose(scores, expect, atol=1e-5)


def test_known_outputs_map_to_known_yolo_line(labeller, monkeypatch):
    # synthetic head outputs: one patch fires for 'sign' with a box at (0.5, 0.25, 0.2, 0.1) of the padded square
    m = labeller.model
    n_p = m.box_bias.shape[0]

    def fake_boxes(feats, fmap, *a, **k):
        b = torch.full((feats.shape[0], n_p, 4), 0.01)
        b[:, 5] = torch.tensor([0.5, 0.25, 0.2, 0.1])
        return b

    def fake_logits(feats, q, mask):
        lg = torch.full((feats.shape[0], n_p, q.shape[1]), -10.0)
        lg[:, 5, -1] = 10.0  # the last prompt is the sign's
        return lg, None

    monkeypatch.setattr(m, "box_predictor", fake_boxes)
    monkeypatch.setattr(m, "class_predictor", fake_logits)
    r = labeller.label([np.zeros((100, 200, 3), np.uint8)])[0]  # 200 wide, 100 high
    # pixels: x 80..120, y 40..60 -> YOLO of a 200x100 image: cx 0.5, cy 0.5, w 0.2, h 0.2
    assert to_yolo_lines(r["boxes"], r["classes"], 200, 100) == "2 0.500000 0.500000 0.200000 0.200000\n"
    assert r["auto"]["boxes"][0].tolist() == pytest.approx([0.5, 0.5, 0.2, 0.2])
    assert r["auto"]["scores"].shape == (min(300, n_p), 3)


def args_for(tiny_owlv2, data, out, *extra):
    return get_args_parser().parse_args(["--data", str(data), "--model", str(tiny_owlv2), "--out", str(out),
                                         "--device", "cpu", "--workers", "0", "--batch-size", "4", *extra])


def test_label_dataset_resume_settings_shards_and_training(tiny_owlv2, tiny_demo, tmp_path):
    out = tmp_path / "lab"
    src_train = tiny_demo.parent / "demo" / "images" / "train"
    n = len(list(src_train.glob("*.jpg")))
    c = label_dataset(args_for(tiny_owlv2, tiny_demo, out, "--conf", "0.0"))
    assert c["labelled"] == n and c["corrupt"] == 0
    labels = sorted((out / "labels" / "train").glob("*.txt"))
    assert len(labels) == n and len(list((out / "auto_labels" / "train").glob("*.npz"))) == n
    assert all((out / "images" / "train" / f"{p.stem}.jpg").is_symlink() for p in labels)
    # val keeps its ground truth
    val = sorted((tiny_demo.parent / "demo" / "labels" / "val").glob("*.txt"))
    assert (out / "labels" / "val" / val[0].name).read_text() == val[0].read_text()
    man = json.loads((out / "manifest.json").read_text())
    assert man["settings"]["conf"] == [0.0] and "transformers" in man["versions"]
    a = np.load(out / "auto_labels" / "train" / f"{labels[0].stem}.npz")
    assert a["scores"].shape[1] == 3 and a["boxes"].shape[1] == 4
    # resume: nothing left to do
    assert label_dataset(args_for(tiny_owlv2, tiny_demo, out, "--conf", "0.0"))["skipped_done"] == n
    # other settings: refused, then --overwrite relabels everything
    with pytest.raises(RuntimeError, match="conf"):
        label_dataset(args_for(tiny_owlv2, tiny_demo, out, "--conf", "0.5"))
    assert label_dataset(args_for(tiny_owlv2, tiny_demo, out, "--conf", "0.5", "--overwrite"))["labelled"] == n
    # the new dataset trains
    from yolov5_coteach.cli import get_args_parser as train_parser, main as train

    t = train(train_parser().parse_args(["--data", str(out / "data.yaml"), "--cfg", "yolov5n.yaml", "--imgsz", "64",
                                         "--epochs", "1", "--batch-size", "8", "--device", "cpu", "--workers", "0",
                                         "--no-plots", "--project", str(tmp_path / "runs")]))
    assert t.best.is_file()


def test_label_dataset_keeps_val_ignore_regions_and_writes_the_band(tiny_owlv2, tiny_demo, tmp_path):
    """val keeps its ground truth's ignore regions (evaluation honours them); ``--ignore-conf`` writes the band from
    the auto labels just written (``ignore_band.write_band``), which a rerun of the band replaces."""
    import shutil

    from yolov5_coteach.ignore_band import MANIFEST, band_regions

    src = tmp_path / "src"
    shutil.copytree(tiny_demo.parent / "demo", src, ignore=shutil.ignore_patterns("*.cache"))
    val = sorted((src / "images" / "val").glob("*.jpg"))[0]
    (src / "ignore" / "val").mkdir(parents=True)
    (src / "ignore" / "val" / f"{val.stem}.txt").write_text("0.5 0.5 0.2 0.2\n")
    data = tmp_path / "src.yaml"
    data.write_text(yaml.safe_dump({"path": str(src), "train": "images/train", "val": "images/val", "names": NAMES}))
    out = tmp_path / "lab"
    c = label_dataset(args_for(tiny_owlv2, data, out, "--conf", "0.5", "--ignore-conf", "0.01"))
    assert (out / "ignore" / "val" / f"{val.stem}.txt").read_text() == "0.5 0.5 0.2 0.2\n"
    band = c["ignore_band"]
    assert band["images"] == c["labelled"] and band["regions"] > 0  # a random teacher scores plenty over 0.01
    assert json.loads((out / MANIFEST).read_text())["conf"] == 0.01
    stem = sorted((out / "ignore_band" / "train").glob("*.txt"))[0].stem
    with np.load(out / "auto_labels" / "train" / f"{stem}.npz") as z:
        boxes, scores = np.asarray(z["boxes"], np.float32), np.asarray(z["scores"], np.float32)
    rows = np.loadtxt(out / "labels" / "train" / f"{stem}.txt", ndmin=2).reshape(-1, 5)
    expected = band_regions(boxes, scores, rows[:, 1:], 0.01)
    assert np.allclose(np.loadtxt(out / "ignore_band" / "train" / f"{stem}.txt", ndmin=2), expected, atol=1e-5)


def test_shards_cover_once_and_corrupt_images_are_counted(tiny_owlv2, tmp_path):
    src = tmp_path / "imgs"
    src.mkdir()
    for i in range(7):
        cv2.imwrite(str(src / f"{i}.png"), np.full((20, 40, 3), i * 30, np.uint8))
    (src / "7.png").write_bytes(b"broken")
    seen = []
    for i in range(3):
        a = get_args_parser().parse_args(["--source", str(src), "--names", "car,person,sign", "--model", str(tiny_owlv2),
                                          "--out", str(tmp_path / "o"), "--device", "cpu", "--workers", "0",
                                          "--shard", f"{i}/3"])
        c = label_dataset(a)
        seen.append(c["images"])
    from yolov5_coteach.label_dataset import main as label_main

    merged = label_main(get_args_parser().parse_args(["--out", str(tmp_path / "o"), "--merge"]))
    assert merged["counts"]["images"] == 8 and merged["counts"]["corrupt"] == 1 and merged["missing_shards"] == []
    labels = sorted(p.stem for p in (tmp_path / "o" / "labels" / "train").glob("*.txt"))
    assert sum(seen) == 8 and labels == [str(i) for i in range(7)]  # each once; the corrupt one has no label
    assert "7.png" in (tmp_path / "o" / "corrupt.txt").read_text()
    # the band of a sharded run is written once every shard is in: at --merge
    with pytest.raises(SystemExit):  # a floor out of (0, 1) is refused before any image is labelled
        get_args_parser().parse_args(["--out", str(tmp_path / "o"), "--merge", "--ignore-conf", "1.5"])
    merge = ["--out", str(tmp_path / "o"), "--merge", "--ignore-conf", "0.01"]
    merged = label_main(get_args_parser().parse_args(merge))
    assert merged["ignore_band"]["images"] == 7 and (tmp_path / "o" / "ignore_band.json").is_file()
    data = yaml.safe_load((tmp_path / "o" / "data.yaml").read_text())
    assert data["names"] == NAMES


def test_eval_gives_map(tiny_owlv2, tiny_demo, tmp_path):
    c = label_dataset(args_for(tiny_owlv2, tiny_demo, tmp_path / "e", "--eval"))
    assert 0.0 <= c["eval"]["mAP50"] <= 1.0 and 0.0 <= c["eval"]["mAP50-95"] <= c["eval"]["mAP50"] + 1e-9
    assert (tmp_path / "e" / "eval.json").is_file()


def test_per_class_threshold_on_each_class_score():
    # car 0.35 against its 0.5, cyclist 0.25 against its 0.2: the box passes as a cyclist (issue 11, fix 2)
    b, s, c = select_pseudo(torch.tensor([[0.0, 0.0, 10.0, 10.0]]), torch.tensor([[0.35, 0.25]]),
                            torch.tensor([0.5, 0.2]), iou=0.5)
    assert c.tolist() == [1] and s.tolist() == [0.25]


def test_one_label_per_object_across_classes():
    # car 0.60 and van 0.58 on the same object (IoU 0.95): one label, the car (issue 11, fix 1); a van beside it stays
    boxes = torch.tensor([[0.0, 0.0, 100.0, 50.0], [0.0, 0.0, 100.0, 47.5], [200.0, 0.0, 300.0, 50.0]])
    scores = torch.tensor([[0.60, 0.10], [0.10, 0.58], [0.0, 0.9]])
    b, s, c = select_pseudo(boxes, scores, torch.tensor([0.3, 0.3]), iou=0.5)
    assert c.tolist() == [1, 0] and b[1].tolist() == [0.0, 0.0, 100.0, 50.0]
    _, _, c = select_pseudo(boxes, scores, torch.tensor([0.3, 0.3]), iou=0.5, agnostic_iou=None)
    assert sorted(c.tolist()) == [0, 1, 1]  # the old behaviour: both labels survive class-wise NMS


def test_auto_labels_filtered_and_fused():
    from yolov5_coteach.labeller import auto_candidates

    # box 0 squashed to zero height in the padding (clipped), boxes 1 and 2 the same object from two TTA views
    boxes = torch.tensor([[0.0, 100.0, 50.0, 100.0], [10.0, 10.0, 40.0, 40.0], [10.5, 10.0, 40.0, 40.5],
                          [60.0, 60.0, 80.0, 80.0]])
    scores = torch.tensor([[0.99], [0.8], [0.7], [0.5]])
    assert auto_candidates(boxes, scores, 10).tolist() == [1, 2, 3]  # sized boxes only (fix 4)
    assert auto_candidates(boxes, scores, 10, fuse_iou=0.5).tolist() == [1, 3]  # views fused before the top-K
    assert auto_candidates(boxes, scores, 1, fuse_iou=0.5).tolist() == [1]


def test_zoom_crop_edge_pieces_dropped():
    from yolov5_coteach.labeller import off_crop_edge

    # a 300x100 image, middle crop x 100..200: a box ending on the crop's right edge (an object cut by the crop)
    # and one starting on its left edge are pieces; a box inside stays; a crop edge on the image border is no cut
    b = torch.tensor([[50.0, 10.0, 100.0, 60.0], [0.0, 10.0, 30.0, 60.0], [20.0, 10.0, 60.0, 60.0]])
    assert off_crop_edge(b, 100, 100, (False, 100, 0), 300, 100).tolist() == [False, False, True]
    assert off_crop_edge(b, 100, 100, (False, 0, 0), 300, 100).tolist() == [False, True, True]  # left crop
    assert off_crop_edge(b, 300, 100, (True, 0, 0), 300, 100).all()  # the flipped full view: nothing cut


def test_bf16_refused_without_bf16_units():
    from yolov5_coteach.labeller import LabellerConfig, OwlLabeller, cpu_has_bf16

    assert not cpu_has_bf16("flags\t\t: fpu sse avx2 avx512f avx512bw")
    assert cpu_has_bf16("flags : fpu avx512f avx512_bf16") and cpu_has_bf16("flags : amx_bf16 amx_tile")
    if not cpu_has_bf16():  # this machine (checked before the model is loaded)
        with pytest.raises(ValueError, match="no bf16 units"):
            OwlLabeller(LabellerConfig(model="unused", prompts={0: ["a car"]}, dtype="bf16"), {0: "car"}, "cpu")


def test_same_file_names_in_two_folders_stay_apart(tiny_owlv2, tmp_path):
    for d in ("a", "b"):
        (tmp_path / "src" / d).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "src" / d / "000001.png"), np.full((20, 40, 3), 60 if d == "a" else 200, np.uint8))
    lst = tmp_path / "train.txt"
    lst.write_text(f"{tmp_path / 'src' / 'a' / '000001.png'}\n{tmp_path / 'src' / 'b' / '000001.png'}\n")
    a = get_args_parser().parse_args(["--source", str(lst), "--names", "car,person,sign", "--model", str(tiny_owlv2),
                                      "--out", str(tmp_path / "o"), "--device", "cpu", "--workers", "0", "--conf", "0"])
    assert label_dataset(a)["labelled"] == 2  # before the fix: both wrote labels/train/000001.txt (fix 6)
    got = sorted(str(p.relative_to(tmp_path / "o" / "labels" / "train")) for p in
                 (tmp_path / "o" / "labels" / "train").rglob("*.txt"))
    assert got == ["a/000001.txt", "b/000001.txt"]
    assert label_dataset(a)["skipped_done"] == 2  # resume finds both


def test_skip_padding_exact_on_square_and_boxes_in_place(tiny_owlv2):
    from yolov5_coteach.labeller import LabellerConfig, OwlLabeller, image_patch_grid

    assert image_patch_grid([(375, 1242)], 960, 16) == (19, 60)  # a KITTI frame: 41 of 60 patch rows are padding
    assert image_patch_grid([(100, 100)], 64, 16) == (4, 4) and image_patch_grid([(30, 100), (100, 50)], 64, 16) == (4, 4)
    names = {0: "car", 1: "person", 2: "sign"}
    cfgs = [LabellerConfig(model=str(tiny_owlv2), prompts=class_prompts(names), skip_padding=s) for s in (False, True)]
    full, skip = (OwlLabeller(c, names, "cpu") for c in cfgs)
    rng = np.random.default_rng(0)
    square = rng.integers(0, 255, (48, 48, 3), dtype=np.uint8)
    (b0, s0, o0), = full.predict_raw([square])
    (b1, s1, o1), = skip.predict_raw([square])
    assert torch.allclose(b0, b1, atol=1e-4) and torch.allclose(s0, s1, atol=1e-5)  # nothing cropped: identical
    wide = rng.integers(0, 255, (16, 64, 3), dtype=np.uint8)  # 64 px square, image in the top 16 px = 1 of 4 rows
    (bf, _, _), = full.predict_raw([wide])
    (bs, _, _), = skip.predict_raw([wide])
    assert len(bs) == 4 and len(bf) == 16  # only the image's patch row is run
    assert (bs[:, 3] <= 16).all() and (bs[:, 2] <= 64).all()  # pixel boxes of the image, clipped as always


def _label_rank(rank, port, argv):
    import os as _os

    _os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
                       MASTER_PORT=str(port))
    label_dataset(get_args_parser().parse_args(argv))
    import torch.distributed as dist

    dist.destroy_process_group()


def test_two_ranks_label_exactly_what_one_process_labels(tiny_owlv2, tmp_path):
    import socket

    import torch.multiprocessing as mp

    src = tmp_path / "imgs"
    src.mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        cv2.imwrite(str(src / f"{i}.png"), rng.integers(0, 255, (24, 48, 3), dtype=np.uint8))
    base = ["--source", str(src), "--names", "car,person,sign", "--model", str(tiny_owlv2), "--device", "cpu",
            "--workers", "0", "--conf", "0.0", "--batch-size", "1"]
    label_dataset(get_args_parser().parse_args([*base, "--out", str(tmp_path / "one")]))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_label_rank, args=(port, [*base, "--out", str(tmp_path / "two")]), nprocs=2, join=True)
    one, two = tmp_path / "one", tmp_path / "two"
    labels = sorted(p.name for p in (one / "labels" / "train").glob("*.txt"))
    assert labels == sorted(p.name for p in (two / "labels" / "train").glob("*.txt")) and len(labels) == 5
    for n in labels:  # byte-identical pseudo labels
        assert (one / "labels" / "train" / n).read_bytes() == (two / "labels" / "train" / n).read_bytes(), n
        a, b = (np.load(d / "auto_labels" / "train" / n.replace(".txt", ".npz")) for d in (one, two))
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
    merged = json.loads((two / "manifest.json").read_text())  # one manifest, joined by rank 0
    assert merged["counts"]["labelled"] == 5 and merged["shards"] == [0, 1] and merged["missing_shards"] == []


def test_cuda_oom_halves_the_batch():
    from types import SimpleNamespace

    from yolov5_coteach.label_dataset import label_with_oom_retry

    seen = []

    class Fake:
        def label(self, images, batch_size):
            seen.append(batch_size)
            if batch_size > 2:
                raise torch.cuda.OutOfMemoryError("CUDA out of memory (simulated)")
            return ["ok"] * len(images)

    args = SimpleNamespace(batch_size=8)
    assert label_with_oom_retry(Fake(), [0, 1, 2], args) == ["ok"] * 3
    assert seen == [8, 4, 2] and args.batch_size == 2  # halved twice, kept for the next batches


@pytest.mark.parametrize("family", ["owlvit", "grounding-dino"])
def test_other_teachers_label_a_dataset_offline(family, tiny_demo, tmp_path):
    """OWL-ViT v1 and Grounding DINO, tiny random models saved here, through the same job: thresholds, NMS, TTA,
    resume and the manifest work as for OWLv2."""
    from yolov5_coteach.owl_offline import save_random_grounding_dino, save_random_owlvit
    from yolov5_coteach.teachers import teacher_family

    words = ["a", "photo", "of", "car", "person", "sign", "man"]
    d = save_random_owlvit(tmp_path / "m") if family == "owlvit" else save_random_grounding_dino(tmp_path / "m", words)
    assert teacher_family(str(d)) == family
    out = tmp_path / "lab"
    c = label_dataset(args_for(d, tiny_demo, out, "--conf", "0.05", "--tta", "flip"))
    n = len(list((tiny_demo.parent / "demo" / "images" / "train").glob("*.jpg")))
    assert c["labelled"] == n and c["corrupt"] == 0
    for p in sorted((out / "labels" / "train").glob("*.txt"))[:5]:
        for line in p.read_text().splitlines():  # valid YOLO lines of the 3 classes, inside the image
            k, *xywh = line.split()
            assert int(k) in (0, 1, 2) and all(0.0 <= float(v) <= 1.0 for v in xywh)
    a = np.load(sorted((out / "auto_labels" / "train").glob("*.npz"))[0])
    assert a["scores"].shape[1] == 3 and len(a["boxes"]) == len(a["objectness"])
    assert json.loads((out / "manifest.json").read_text())["settings"]["model"] == str(d)
    assert label_dataset(args_for(d, tiny_demo, out, "--conf", "0.05", "--tta", "flip"))["skipped_done"] == n
    if family == "grounding-dino":
        with pytest.raises(ValueError, match="skip-padding"):
            label_dataset(args_for(d, tiny_demo, tmp_path / "x", "--skip-padding"))


def test_grounding_dino_caption_tokens_map_to_their_prompts(tmp_path):
    import torch as _t

    from yolov5_coteach.owl_offline import save_random_grounding_dino
    from yolov5_coteach.teachers import GroundingDinoTeacher, boxes_to_pixels

    d = save_random_grounding_dino(tmp_path / "gd", ["a", "car", "traffic", "light"])
    t = GroundingDinoTeacher(str(d), _t.device("cpu"), _t.float32)
    t.encode_prompts(["a car", "a traffic light"])
    assert t.caption == "a car . a traffic light ."
    # [CLS] a car . a traffic light . [SEP]
    assert t.token_prompt.tolist() == [-1, 0, 0, -1, 1, 1, 1, -1, -1]
    with pytest.raises(ValueError, match="must not contain"):
        t.encode_prompts(["a car. parked"])
    # Grounding DINO / OWL-ViT boxes are normalised to the image itself, not to a padded square
    got = boxes_to_pixels(_t.tensor([[0.5, 0.5, 0.2, 0.2]]), 200, 100, square=False)
    assert _t.allclose(got, _t.tensor([[80.0, 40.0, 120.0, 60.0]]))
