"""Configs found by name from any folder; the KITTI download step, offline, on a small archive made here."""

import zipfile

import cv2
import numpy as np
import pytest
import yaml

from yolov5_coteach.resources import available, find_config, resolve_config


def test_our_configs_resolve_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no repo file in reach of a relative path
    for name in ("demo.yaml", "kitti.yaml", "acdc.yaml", "bdd100k.yaml"):
        p = resolve_config(name, "data")
        assert p.endswith(name) and yaml.safe_load(open(p))["names"]
    assert resolve_config("hyp.coteach.yaml", "hyp").endswith("hyp.coteach.yaml")
    assert find_config("kitti", "data") == find_config("kitti.yaml", "data")
    assert yaml.safe_load(open(resolve_config("kitti.yaml", "data")))["names"][0] == "Car"  # ours, not Ultralytics'
    assert {"demo.yaml", "kitti.yaml"} <= set(available("data"))


def test_paths_and_ultralytics_names_pass_through(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mine = tmp_path / "my.yaml"
    mine.write_text("names: {0: a}\n")
    assert resolve_config("my.yaml", "data") == str(mine)  # a file in the current folder
    assert resolve_config(str(mine), "data") == str(mine)
    assert resolve_config("coco8.yaml", "data") == "coco8.yaml"  # Ultralytics' own, left to Ultralytics
    own = tmp_path / "kitti.yaml"  # a user's kitti.yaml in the current folder is the one they mean, not ours
    own.write_text("names: {0: mine}\n")
    assert resolve_config("kitti.yaml", "data") == str(own) and resolve_config("kitti", "data") == str(find_config("kitti.yaml", "data"))
    with pytest.raises(FileNotFoundError, match=r"--data 'kitty.yaml'.*kitti\.yaml"):
        resolve_config("kitty.yaml", "data")
    with pytest.raises(FileNotFoundError, match="--hyp 'nope.yaml'.*hyp.coteach.yaml"):
        resolve_config("nope.yaml", "hyp")


def _ultralytics_kitti_zip(tmp_path):
    """A 3-image stand-in of Ultralytics' kitti.zip: kitti/{images,labels}/{train,val}, 8 classes (7 = misc)."""
    root = tmp_path / "src" / "kitti"
    rows = {"train": {"000001": "0 0.5 0.5 0.2 0.2\n7 0.1 0.1 0.05 0.05\n6 0.7 0.5 0.3 0.4\n",
                      "000002": ""},
            "val": {"000003": "7 0.5 0.5 0.1 0.1\n3 0.2 0.6 0.05 0.2\n"}}
    for split, files in rows.items():
        (root / "images" / split).mkdir(parents=True)
        (root / "labels" / split).mkdir(parents=True)
        for stem, txt in files.items():
            cv2.imwrite(str(root / "images" / split / f"{stem}.png"), np.zeros((37, 124, 3), np.uint8))
            (root / "labels" / split / f"{stem}.txt").write_text(txt)
    z = tmp_path / "kitti.zip"
    with zipfile.ZipFile(z, "w") as f:
        for p in root.rglob("*"):
            f.write(p, p.relative_to(tmp_path / "src"))
    return z


def test_kitti_yolo_archive_drops_misc_and_keeps_ids(tmp_path):
    from yolov5_coteach.convert.__main__ import get_args_parser, main

    z = _ultralytics_kitti_zip(tmp_path)
    w = main(get_args_parser().parse_args(["kitti-yolo", "--src", str(z), "--out", str(tmp_path / "k")]))
    out = tmp_path / "k"
    assert (out / "labels" / "train" / "000001.txt").read_text().split("\n")[:2] == [
        "0 0.500000 0.500000 0.200000 0.200000", "6 0.700000 0.500000 0.300000 0.400000"]
    assert (out / "labels" / "train" / "000002.txt").read_text() == ""  # an image without boxes stays, empty
    assert (out / "labels" / "val" / "000003.txt").read_text().startswith("3 0.200000")
    assert w.stats.dropped["misc"] == 2 and dict(w.stats.images) == {"train": 2, "val": 1}
    data = yaml.safe_load(open(out / "data.yaml"))
    assert list(data["names"].values())[-1] == "Tram" and len(data["names"]) == 7 and "prompts" in data


def test_kitti_yaml_offline_says_how_to_get_it(tmp_path):
    from yolov5_coteach.convert.common import DatasetNotFoundError
    from yolov5_coteach.convert.kitti_yolo import download

    with pytest.raises(DatasetNotFoundError, match=r"(?s)KITTI is not at .*kitti-yolo --src kitti.zip"):
        download(tmp_path / "kitti_yolo")  # the tests run with YOLO_OFFLINE=1


def test_cli_reports_a_missing_dataset_without_traceback(tmp_path, monkeypatch, capsys):
    from yolov5_coteach.cli import cli

    monkeypatch.chdir(tmp_path)
    y = yaml.safe_load(open(resolve_config("kitti.yaml", "data")))
    y["path"] = str(tmp_path / "kitti_yolo")
    (tmp_path / "k.yaml").write_text(yaml.safe_dump(y))
    with pytest.raises(SystemExit, match="KITTI is not at"):
        cli(["--data", str(tmp_path / "k.yaml"), "--cfg", "yolov5n.yaml", "--epochs", "1", "--device", "cpu",
             "--project", str(tmp_path / "runs")])
