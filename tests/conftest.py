"""Offline, isolated Ultralytics for every test (set before ultralytics is imported)."""

import os
import tempfile

_cfg = tempfile.mkdtemp(prefix="yolo_cfg_")
os.environ.setdefault("YOLO_CONFIG_DIR", _cfg)
os.environ.setdefault("YOLO_OFFLINE", "1")
os.environ.setdefault("YOLO_AUTOINSTALL", "0")
os.environ.setdefault("ULTRALYTICS_SKIP_REQUIREMENTS_CHECKS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("YOLO_VERBOSE", "False")
# matplotlib's config and font cache, and onnxruntime's device id (~/.cache/Microsoft), go to a temp home too: the
# tests write nothing under the user's ~/.config or ~/.cache
_home = tempfile.mkdtemp(prefix="coteach_home_")
os.environ.setdefault("MPLCONFIGDIR", os.path.join(_home, "matplotlib"))
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_home, "cache"))

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(2)


@pytest.fixture(scope="session")
def tiny_demo(tmp_path_factory):
    """A tiny generated demo dataset and its data yaml (16 train / 8 val images, 64 px)."""
    import yaml

    from yolov5_coteach.demo import NAMES, make_demo

    root = tmp_path_factory.mktemp("demo")
    make_demo(root / "demo", n_train=16, n_val=8, size=64, seed=0)
    data = {"path": str(root / "demo"), "train": "images/train", "val": "images/val", "names": NAMES}
    p = root / "demo.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture(scope="session")
def tiny_owlv2(tmp_path_factory):
    """A tiny randomly initialised OWLv2 + in-memory CLIP tokenizer saved to disk: the real from_pretrained path."""
    from yolov5_coteach.owl_offline import save_random_owlv2

    return save_random_owlv2(tmp_path_factory.mktemp("owlv2"), image_size=64, tiny=True)


@pytest.fixture(scope="session")
def coteach_run(tiny_demo, tmp_path_factory):
    """One 2-epoch co-teaching run on the tiny demo (shared: treat the trainer as read-only)."""
    from yolov5_coteach.cli import get_args_parser, main

    args = ["--data", str(tiny_demo), "--project", str(tmp_path_factory.mktemp("runs")), "--cfg", "yolov5n.yaml",
            "--imgsz", "64", "--batch-size", "8", "--device", "cpu", "--workers", "0", "--no-plots", "--exist-ok",
            "--noise-rate", "0.3", "--ramp-epochs", "1", "--epochs", "2", "--name", "co"]
    return main(get_args_parser().parse_args(args))


def augment_free_train_set(data_yaml, batch: int = 4):
    """The tiny demo's train split as the trainer builds it (an ``IgnoreRegionDataset``), with every augmentation off,
    so a sample's boxes are its labels."""
    from pathlib import Path

    import yaml
    from ultralytics.cfg import get_cfg
    from ultralytics.data import build_yolo_dataset

    from yolov5_coteach.ignore_regions import IgnoreRegionDataset

    data = yaml.safe_load(Path(data_yaml).read_text())
    data["nc"] = len(data["names"])
    cfg = get_cfg(overrides={"imgsz": 64, "mosaic": 0.0, "fliplr": 0.0, "hsv_h": 0.0, "hsv_s": 0.0, "hsv_v": 0.0,
                             "translate": 0.0, "scale": 0.0, "erasing": 0.0, "mixup": 0.0, "copy_paste": 0.0})
    return IgnoreRegionDataset.from_dataset(
        build_yolo_dataset(cfg, str(Path(data["path"]) / data["train"]), batch, data, mode="train"))
