"""The ignore band (``ignore_band.py``): sub-threshold auto labels no pseudo label covers become ignore regions."""

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import augment_free_train_set
from yolov5_coteach.ignore_band import MANIFEST, band_regions, write_band
from yolov5_coteach.ignore_regions import BAND_CLASS, split_ignore_rows


def test_band_regions_by_hand():
    labels = np.array([[0.5, 0.5, 0.2, 0.2]])
    boxes = np.array([
        [0.5, 0.5, 0.2, 0.2],  # the label's own object (IoU 1): covered
        [0.55, 0.5, 0.2, 0.2],  # IoU 0.15 / 0.25 = 0.6 with the label: still covered at 0.5
        [0.2, 0.2, 0.1, 0.1],  # free, score 0.2: a region
        [0.8, 0.2, 0.1, 0.1],  # free, score 0.25: a region, and the first (best score first)
        [0.8, 0.8, 0.1, 0.1],  # free, but 0.09 < 0.1
    ])
    scores = np.array([[0.9, 0.0], [0.2, 0.0], [0.0, 0.2], [0.25, 0.1], [0.09, 0.05]])
    r = band_regions(boxes, scores, labels, 0.1)
    assert r.tolist() == [[0.8, 0.2, 0.1, 0.1], [0.2, 0.2, 0.1, 0.1]]
    # a stricter cover: the half-overlapping box is no longer the label's object
    assert len(band_regions(boxes, scores, labels, 0.1, cover_iou=0.7)) == 3
    assert band_regions(boxes, scores, np.zeros((0, 4)), 0.1).shape == (4, 4)  # no labels: every box over 0.1
    assert band_regions(np.zeros((0, 4)), np.zeros((0, 2)), labels, 0.1).shape == (0, 4)


def test_size_guard_by_hand(tmp_path):
    """A band box over max_area of the image (a whole street scored "car") is no region, and is counted."""
    from yolov5_coteach.ignore_band import get_args_parser, main, too_large
    from yolov5_coteach.labeller import save_npz_atomic
    from yolov5_coteach.noise import write_text_atomic

    # areas 0.01, 0.3, 0.63 and 0.81; the 0.81 one scores under the floor
    boxes = np.array([[0.2, 0.2, 0.1, 0.1], [0.5, 0.5, 0.6, 0.5], [0.5, 0.5, 0.9, 0.7], [0.5, 0.5, 0.9, 0.9]])
    scores = np.array([[0.2], [0.2], [0.25], [0.05]])
    assert sorted(band_regions(boxes, scores, np.zeros((0, 4)), 0.1).tolist()) == sorted(boxes[:2].tolist())
    none = np.zeros((0, 4))
    assert too_large(boxes, scores, none, 0.1) == 1 and too_large(boxes, scores, none, 0.01) == 2
    # a label on the big box: it is that label's object, not a region left out for its size
    assert too_large(boxes, scores, boxes[2:3], 0.1) == 0
    # no limit: the 0.63 box is a region too (IoU 0.48 with the 0.3 one, under the merge IoU); a limit of 0.2: one
    assert len(band_regions(boxes, scores, np.zeros((0, 4)), 0.1, max_area=1.0)) == 3
    assert band_regions(boxes, scores, np.zeros((0, 4)), 0.1, max_area=0.2).tolist() == [boxes[0].tolist()]
    assert too_large(boxes, scores, none, 0.1, max_area=0.2) == 2
    save_npz_atomic(tmp_path / "auto_labels/train/a.npz", boxes=boxes, scores=scores)
    write_text_atomic(tmp_path / "labels/train/a.txt", "")
    counts = main(get_args_parser().parse_args(["--data", str(tmp_path)]))
    assert counts["regions"] == 2 and counts["too_large"] == 1
    assert json.loads((tmp_path / MANIFEST).read_text())["max_area"] == 0.4
    counts = write_band(tmp_path, 0.1, max_area=1.0)
    assert counts["too_large"] == 0 and json.loads((tmp_path / MANIFEST).read_text())["max_area"] == 1.0
    with pytest.raises(ValueError, match=r"max_area must be in \(0, 1\]"):
        write_band(tmp_path, 0.1, max_area=0.0)
    with pytest.raises(SystemExit):
        get_args_parser().parse_args(["--data", str(tmp_path), "--max-area", "1.5"])


def _band_dataset(tmp_path, tiny_demo, **kw):
    from yolov5_coteach.demo import simulated_auto_labels

    out = tmp_path / "band"
    simulated_auto_labels(tiny_demo.parent / "demo", out, seed=0, **kw)
    return out


def test_write_band_on_simulated_auto_labels(tmp_path, tiny_demo):
    out = _band_dataset(tmp_path, tiny_demo, missed_seen=1.0, false_boxes=2.0)
    counts = write_band(out, 0.1)
    side = sorted((out / "ignore_band" / "train").glob("*.txt"))
    assert counts["images"] == 16 and counts["images_with_regions"] == len(side) > 0
    assert counts["regions"] == sum(len(p.read_text().splitlines()) for p in side)
    man = json.loads((out / MANIFEST).read_text())
    assert man["conf"] == 0.1 and len(man["sidecars"]) == len(side)
    for p in side:  # every region is an auto label scored >= 0.1 that no label covers
        with np.load(out / "auto_labels" / "train" / f"{p.stem}.npz") as z:
            boxes, scores = np.asarray(z["boxes"]), np.asarray(z["scores"], np.float32)
        for r in np.loadtxt(p, ndmin=2):
            i = np.abs(boxes - r).max(1).argmin()
            assert np.abs(boxes[i] - r).max() < 1e-5 and scores[i].max() >= 0.1
    # the trainer's dataset reads them through the image links as band rows (class -2): what training leaves out of
    # the background, while mining may still take an object inside one
    ds = augment_free_train_set(out / "data.yaml")
    assert sum(len(r) for r in ds.band.values()) == counts["regions"] and not ds.regions
    stem = side[0].stem
    i = next(k for k, lb in enumerate(ds.labels) if Path(lb["im_file"]).stem == stem)
    batch = split_ignore_rows(ds.collate_fn([ds[i]]))
    assert batch["ignore_kind"].tolist() == [BAND_CLASS] * len(np.loadtxt(side[0], ndmin=2))
    # a stricter band replaces the sidecars, and removes those it no longer writes (here through the CLI)
    from yolov5_coteach.ignore_band import get_args_parser, main

    stricter = main(get_args_parser().parse_args(["--data", str(out), "--conf", "0.29"]))
    assert stricter["regions"] < counts["regions"]
    assert len(list((out / "ignore_band" / "train").glob("*.txt"))) == stricter["images_with_regions"]


def test_write_band_leaves_ignore_regions_alone_and_skips_bad_files(tmp_path, tiny_demo, capsys):
    out = _band_dataset(tmp_path, tiny_demo)
    with pytest.raises(FileNotFoundError, match="no auto labels"):
        write_band(tmp_path / "nowhere", 0.1)
    with pytest.raises(ValueError, match="conf"):
        write_band(out, 1.5)
    dontcare = out / "ignore" / "train" / "train_00000.txt"  # a converter's region: never the band's to touch
    dontcare.parent.mkdir(parents=True)
    dontcare.write_text("0.5 0.5 0.1 0.1\n")
    autos = sorted((out / "auto_labels" / "train").glob("*.npz"))
    autos[0].write_bytes(b"not an npz")
    lab = out / "labels" / "train" / f"{autos[1].stem}.txt"
    lab.write_text(lab.read_text() + "7 0.5 0.5 oops 0.1\n")
    (out / "labels" / "train" / f"{autos[2].stem}.txt").unlink()
    counts = write_band(out, 0.1)
    assert counts["bad"] == 1 and counts["no_labels"] == 1 and counts["bad_label_lines"] == 1
    assert counts["images"] == 14
    err = capsys.readouterr().out
    assert str(autos[0]) in err and f"{autos[1].stem}.txt:" in err
    assert dontcare.read_text() == "0.5 0.5 0.1 0.1\n"


def test_simulated_teacher_knobs(tmp_path, tiny_demo):
    """``missed_seen`` 0: no missed object reaches 0.05; ``false_boxes``: extra boxes that match no object."""
    log = json.loads((tiny_demo.parent / "demo" / "noise.json").read_text())["images"]
    n_missed = sum(len(r["missed"]) for r in log.values())
    n_labels = sum(len(r["tags"]) for r in log.values())
    assert n_missed > 0
    blind = _band_dataset(tmp_path / "a", tiny_demo, missed_seen=0.0)
    kind = _band_dataset(tmp_path / "b", tiny_demo, false_boxes=3.0)

    def autos(root):
        out = []
        for p in sorted((root / "auto_labels" / "train").glob("*.npz")):
            with np.load(p) as z:
                out.append(np.asarray(z["scores"], np.float32).max(1))
        return np.concatenate(out)

    a, b = autos(blind), autos(kind)
    assert len(a) == n_labels + n_missed and (a < 0.05).sum() == n_missed  # the labels' own scores are >= 0.3
    assert len(b) > n_labels + n_missed and ((b >= 0.05) & (b < 0.3)).sum() >= len(b) - n_labels
    assert (blind / "noise.json").is_file() and (blind / "clean" / "labels" / "train").is_dir()  # the probe's truth


def test_audit_band_by_hand(tmp_path, capsys):
    """Against hand labels: which share of the band is missed objects (precision), which share of the missed objects
    the band holds (recall), per floor; images without hand labels are not audited; nothing is written."""
    from yolov5_coteach.ignore_band import audit_band, get_args_parser, main
    from yolov5_coteach.labeller import save_npz_atomic
    from yolov5_coteach.noise import write_text_atomic

    free_a, free_b, obj = [0.2, 0.2, 0.1, 0.1], [0.7, 0.7, 0.1, 0.1], [0.5, 0.5, 0.2, 0.2]
    save_npz_atomic(tmp_path / "auto_labels/train/a.npz", boxes=np.array([free_a, free_b, obj]),
                    scores=np.array([[0.2, 0.0], [0.0, 0.15], [0.9, 0.0]]))
    save_npz_atomic(tmp_path / "auto_labels/train/b.npz", boxes=np.array([free_a]), scores=np.array([[0.5, 0.0]]))
    write_text_atomic(tmp_path / "labels/train/a.txt", "0 0.5 0.5 0.2 0.2\n")  # the pseudo label covers `obj`
    write_text_atomic(tmp_path / "labels/train/b.txt", "")
    # a's hand labels: the labelled object, one missed object the band holds (free_a), one it does not, a bad line
    write_text_atomic(tmp_path / "truth/a.txt", "0 0.5 0.5 0.2 0.2\n1 0.2 0.2 0.1 0.1\n0 0.9 0.1 0.05 0.05\n0 x\n")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    rows = audit_band(tmp_path, tmp_path / "truth", [0.25, 0.1, 0.18])
    assert [(r["conf"], r["regions"], r["on_missed"], r["precision"], r["in_band"], r["recall"]) for r in rows] == [
        (0.1, 2, 1, 0.5, 1, 0.5), (0.18, 1, 1, 1.0, 1, 0.5), (0.25, 0, 0, None, 0, 0.0)]
    assert rows[0]["missed"] == 2 and rows[0]["images"] == 1 and rows[0]["unaudited"] == 1
    assert rows[0]["bad_truth_lines"] == 1 and [r["too_large"] for r in rows] == [0, 0, 0]
    # with a limit under the free boxes' area (0.01) both are too large at 0.1, none at 0.25 (under it); obj (0.04)
    # never counts: a pseudo label covers it
    rows = audit_band(tmp_path, tmp_path / "truth", [0.1, 0.25], max_area=0.005)
    assert [(r["too_large"], r["regions"]) for r in rows] == [(2, 0), (0, 0)]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    # the CLI prints the table
    out = main(get_args_parser().parse_args(["--data", str(tmp_path), "--audit", str(tmp_path / "truth"),
                                             "--confs", "0.1", "0.25"]))
    text = capsys.readouterr().out
    assert [r["regions"] for r in out] == [2, 0] and "1 images with hand labels (1 without" in text
    assert "2 hand-labelled objects no pseudo label covers" in text and "50 %" in text
    with pytest.raises(FileNotFoundError, match="truth label folder"):
        audit_band(tmp_path, tmp_path / "nowhere", [0.1])
    with pytest.raises(ValueError, match="every conf"):
        audit_band(tmp_path, tmp_path / "truth", [0.1, 1.0])


def test_cli_errors_name_the_problem(tmp_path, capsys):
    from yolov5_coteach.ignore_band import cli

    with pytest.raises(SystemExit, match=r"ignore band: error: .*no auto labels under .*nowhere"):
        cli(["--data", str(tmp_path / "nowhere")])
    (tmp_path / "auto_labels" / "train").mkdir(parents=True)
    np.savez(tmp_path / "auto_labels" / "train" / "a.npz", boxes=np.zeros((0, 4)), scores=np.zeros((0, 1)))
    with pytest.raises(SystemExit, match="truth label folder not found"):
        cli(["--data", str(tmp_path), "--audit", str(tmp_path / "truth")])
    for bad in (["--conf", "1.5"], ["--audit", str(tmp_path), "--confs", "0.1", "0"]):
        with pytest.raises(SystemExit) as e:
            cli(["--data", str(tmp_path), *bad])
        assert e.value.code == 2 and "a floor must be in (0, 1)" in capsys.readouterr().err
