import json

import numpy as np
import pytest

from yolov5_coteach.demo import make_demo, make_scene
from yolov5_coteach.noise import (
    NoiseRates,
    corrupt_boxes,
    corrupt_dataset,
    format_yolo_line,
    parse_yolo_line,
    read_label_file,
)


@pytest.mark.parametrize(
    "line, expected",
    [
        ("0 0.5 0.5 0.2 0.1", (0, 0.5, 0.5, 0.2, 0.1)),
        ("2 0.25 0.75 1.0 1.0", (2, 0.25, 0.75, 1.0, 1.0)),
        ("1.0 0.1 0.1 0.1 0.1", (1, 0.1, 0.1, 0.1, 0.1)),
    ],
)
def test_parse_yolo_line(line, expected):
    assert parse_yolo_line(line, nc=3) == pytest.approx(expected)


@pytest.mark.parametrize(
    "line, msg",
    [
        ("0 0.5 0.5 0.2", "expected 5 fields"),
        ("3 0.5 0.5 0.2 0.2", "class id 3 out of range"),
        ("0 1.5 0.5 0.2 0.2", "normalised"),
        ("a 0.5 0.5 0.2 0.2", "non-numeric"),
    ],
)
def test_bad_lines_name_file_and_line(line, msg):
    with pytest.raises(ValueError, match=msg) as e:
        parse_yolo_line(line, nc=3, where="labels/x.txt:4")
    assert "labels/x.txt:4" in str(e.value)


def test_format_line():
    assert format_yolo_line(1, 0.5, 0.25, 0.1, 0.2) == "1 0.500000 0.250000 0.100000 0.200000"


def test_read_label_file_skips_and_reports(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("0 0.5 0.5 0.2 0.2\n9 0.5 0.5 0.2 0.2\n\n1 0.1 0.1 0.1 0.1\n")
    boxes, warnings = read_label_file(p, nc=3)
    assert len(boxes) == 2 and len(warnings) == 1 and f"{p}:2" in warnings[0]


def test_corrupt_boxes_extremes():
    rng = np.random.default_rng(0)
    boxes = [(0, 0.5, 0.5, 0.2, 0.2), (1, 0.2, 0.2, 0.1, 0.3)]
    none = NoiseRates(miss=0, loose=0, wrong=0, halluc=0)
    assert corrupt_boxes(boxes, none, 3, rng) == (boxes, ["clean", "clean"], [])
    allmiss = NoiseRates(miss=1, loose=0, wrong=0, halluc=1)
    noisy, tags, missed = corrupt_boxes(boxes, allmiss, 3, rng, distractors=[(2, 0.7, 0.7, 0.1, 0.1)])
    assert noisy == [(2, 0.7, 0.7, 0.1, 0.1)] and tags == ["halluc"] and missed == [0, 1]
    wrong = NoiseRates(miss=0, loose=0, wrong=1, halluc=0)
    noisy, tags, _ = corrupt_boxes(boxes, wrong, 3, rng)
    assert [b[0] for b in noisy] != [0, 1] and all(b[0] != o[0] for b, o in zip(noisy, boxes)) and tags == ["wrong"] * 2
    loose = NoiseRates(miss=0, loose=1, wrong=0, halluc=0)
    noisy, tags, _ = corrupt_boxes(boxes, loose, 3, rng)
    assert all(0 <= v <= 1 for b in noisy for v in b[1:]) and noisy != boxes


def test_systematic_noise_by_hand():
    rng = np.random.default_rng(0)
    # longer sides 0.2, 0.1, 0.15: with small_side 0.16 the last two are small
    boxes = [(0, 0.5, 0.5, 0.2, 0.1), (1, 0.2, 0.2, 0.05, 0.1), (2, 0.7, 0.7, 0.15, 0.15)]
    small = NoiseRates(miss=0, small_side=0.16, miss_small=1, loose=0, wrong=0, halluc=0)
    assert corrupt_boxes(boxes, small, 3, rng) == ([boxes[0]], ["clean"], [1, 2])
    spare = NoiseRates(miss=1, small_side=0.16, miss_small=0, loose=0, wrong=0, halluc=0)
    assert corrupt_boxes(boxes, spare, 3, rng) == (boxes[1:], ["clean", "clean"], [0])
    # every box confused into class 0: class 0 stays itself (not tagged), the others become 0
    absorb = NoiseRates(miss=0, loose=0, wrong=1, wrong_to=0, halluc=0)
    noisy, tags, _ = corrupt_boxes(boxes, absorb, 3, rng)
    assert [b[0] for b in noisy] == [0, 0, 0] and tags == ["clean", "wrong", "wrong"]
    one_way = NoiseRates(miss=0, loose=0, wrong=1, wrong_from=2, wrong_to=1, halluc=0)
    noisy, tags, _ = corrupt_boxes(boxes, one_way, 3, rng)
    assert [b[0] for b in noisy] == [0, 1, 1] and tags == ["clean", "clean", "wrong"]
    from_only = NoiseRates(miss=0, loose=0, wrong=1, wrong_from=1, halluc=0)
    noisy, tags, _ = corrupt_boxes(boxes, from_only, 3, rng)
    assert noisy[0][0] == 0 and noisy[1][0] in (0, 2) and noisy[2][0] == 2 and tags == ["clean", "wrong", "clean"]


def test_systematic_options_keep_the_default_stream():
    """Off, the new options draw nothing: the profiles measured before them get the very same labels."""
    boxes = [(i % 3, 0.1 + 0.08 * i, 0.5, 0.1 + 0.01 * i, 0.12) for i in range(10)]
    a = corrupt_boxes(boxes, NoiseRates(), 3, np.random.default_rng(5), [(1, 0.5, 0.5, 0.1, 0.1)])
    b = corrupt_boxes(boxes, NoiseRates(small_side=0.0, miss_small=0.9, wrong_from=-1, wrong_to=-1), 3,
                      np.random.default_rng(5), [(1, 0.5, 0.5, 0.1, 0.1)])
    assert a == b


def test_rates_validated():
    with pytest.raises(ValueError, match="miss"):
        NoiseRates(miss=1.5).validate()
    with pytest.raises(ValueError, match="miss_small"):
        NoiseRates(miss_small=-0.1).validate()
    with pytest.raises(ValueError, match=r"'wrong_to' must be -1 \(any\) or a class id in \[0, 2\], got 3"):
        NoiseRates(wrong_to=3).validate(nc=3)
    with pytest.raises(ValueError, match="wrong_from"):
        NoiseRates(wrong_from=-2).validate()
    with pytest.raises(ValueError, match="same class"):
        NoiseRates(wrong_from=1, wrong_to=1).validate()


def test_cli_errors_are_one_line(tmp_path):
    from yolov5_coteach.noise import get_args_parser, main

    src = tmp_path / "labels"
    src.mkdir()
    (src / "a.txt").write_text("0 0.5 0.5 0.2 0.2\n1 0.2 0.2 0.1 0.1\n")
    args = ["--src", str(src), "--out", str(tmp_path / "out"), "--nc", "2", "--miss", "0", "--loose", "0", "--halluc", "0"]
    res = main(get_args_parser().parse_args([*args, "--wrong", "1", "--wrong-to", "0"]))
    assert res["counts"]["wrong"] == 1 and (tmp_path / "out" / "a.txt").read_text().split()[::5] == ["0", "0"]
    with pytest.raises(SystemExit, match=r"noise: error: noise option 'wrong_to' .* got 2"):
        main(get_args_parser().parse_args([*args, "--wrong-to", "2"]))
    with pytest.raises(SystemExit, match="noise: error: label folder not found"):
        main(get_args_parser().parse_args(["--src", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--nc", "2"]))


def test_corrupt_dataset_on_foreign_labels(tmp_path):
    src = tmp_path / "labels"
    src.mkdir()
    for i in range(20):
        (src / f"{i}.txt").write_text("0 0.5 0.5 0.2 0.2\n1 0.2 0.2 0.1 0.1\n")
    res = corrupt_dataset(src, tmp_path / "out", NoiseRates(miss=0.5, loose=0, wrong=0, halluc=0.5), nc=3, seed=0)
    log = json.loads((tmp_path / "out" / "noise.json").read_text())
    assert len(log["images"]) == 20
    assert res["counts"]["missed"] == sum(len(v["missed"]) for v in log["images"].values())
    n_out = sum(len((tmp_path / "out" / f"{i}.txt").read_text().splitlines()) for i in range(20))
    assert n_out == 40 - res["counts"]["missed"] + res["counts"].get("halluc", 0)
    # deterministic for a seed
    res2 = corrupt_dataset(src, tmp_path / "out2", NoiseRates(miss=0.5, loose=0, wrong=0, halluc=0.5), nc=3, seed=0)
    assert res2["counts"] == res["counts"]


def test_demo_is_deterministic_and_cached(tmp_path):
    a = make_demo(tmp_path / "a", n_train=6, n_val=3, size=64, seed=3)
    b = make_demo(tmp_path / "b", n_train=6, n_val=3, size=64, seed=3)
    for sub in ("labels/train", "labels/val", "clean/labels/train"):
        for f in sorted((a / sub).glob("*.txt")):
            assert f.read_text() == (b / sub / f.name).read_text()
    mtime = (a / "demo.json").stat().st_mtime_ns
    make_demo(tmp_path / "a", n_train=6, n_val=3, size=64, seed=3)  # identical spec: not rebuilt
    assert (a / "demo.json").stat().st_mtime_ns == mtime
    noise = json.loads((a / "noise.json").read_text())
    for stem, rec in noise["images"].items():  # one tag per noisy train box
        assert len(rec["tags"]) == len((a / "labels" / "train" / f"{stem}.txt").read_text().splitlines())


def test_demo_generation_waits_for_a_concurrent_one(tmp_path):
    """Two first uses at once (two benchmark runs on a fresh machine) must not delete each other's images: the second
    waits on the first's lock, then finds the dataset built and leaves it as it is."""
    import threading

    from filelock import FileLock

    root = make_demo(tmp_path / "d", n_train=4, n_val=2, size=64, seed=1)
    marker = (root / "demo.json").read_text()
    image = next((root / "images" / "train").glob("*.jpg"))
    mtime = image.stat().st_mtime_ns
    (root / "demo.json").unlink()  # as if another process were still generating
    done = threading.Event()
    with FileLock(str(root / ".demo.lock")):  # that process holds the lock
        t = threading.Thread(target=lambda: (make_demo(root, n_train=4, n_val=2, size=64, seed=1), done.set()))
        t.start()
        assert not done.wait(0.5)  # blocked on the lock
        assert not (root / "demo.json").exists() and image.stat().st_mtime_ns == mtime  # and nothing rewritten
        (root / "demo.json").write_text(marker)  # the other process finishes
    t.join(10)
    assert done.is_set()
    assert image.stat().st_mtime_ns == mtime  # found built: not generated again


def test_demo_rebuilds_an_interrupted_folder(tmp_path):
    root = make_demo(tmp_path / "d", n_train=4, n_val=2, size=64, seed=1)
    for f in (root / "images" / "train").glob("*.jpg"):
        f.unlink()
    (root / "demo.json").write_text('{"spec": ')  # a marker cut short
    make_demo(root, n_train=4, n_val=2, size=64, seed=1)
    assert len(list((root / "images" / "train").glob("*.jpg"))) == 4
    assert json.loads((root / "demo.json").read_text())["counts"]["true"] > 0


def test_scene_boxes_inside_image():
    img, boxes, dis = make_scene(np.random.default_rng(0), 96)
    assert img.shape == (96, 96, 3) and boxes
    for _, cx, cy, w, h in boxes + dis:
        assert 0 <= cx - w / 2 and cx + w / 2 <= 1 and 0 <= cy - h / 2 and cy + h / 2 <= 1
