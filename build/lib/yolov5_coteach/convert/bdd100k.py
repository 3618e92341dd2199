"""BDD100K detection labels -> YOLO, on its official train/val split.

Two label layouts are read: the 2020 detection files ``labels/det_20/det_{train,val}.json`` and the older
``labels/bdd100k_labels_images_{train,val}.json``. Both are lists of ``{"name", "attributes", "labels": [{"category",
"box2d": {"x1", "y1", "x2", "y2"}}]}``. Images are 1280×720 (``images/100k/{train,val}``). ``attributes`` (weather,
scene, time of day) are kept in ``OUT/meta.json``.
"""

from __future__ import annotations

from pathlib import Path

from .coco import load_json
from .common import DatasetWriter, xyxy_to_yolo

# older category names -> the detection classes of data/bdd100k.yaml
ALIASES = {"person": "pedestrian", "motor": "motorcycle", "bike": "bicycle"}


def bdd_boxes(item: dict, index: dict[str, int], w: int, h: int, where: str, stats) -> list[tuple]:
    """YOLO boxes of one BDD100K frame record; non-detection categories (lanes, areas) are dropped."""
    out = []
    for n, lab in enumerate(item.get("labels") or []):
        cat = ALIASES.get(lab.get("category"), lab.get("category"))
        if "box2d" not in lab:
            continue  # poly2d lanes and drivable areas in the old format
        if cat not in index:
            stats.dropped[f"class {cat}"] += 1
            continue
        try:
            b2 = lab["box2d"]
            b = xyxy_to_yolo(b2["x1"], b2["y1"], b2["x2"], b2["y2"], w, h)
        except (KeyError, TypeError, ValueError):
            stats.problem(f"{where}: labels[{n}] has a bad box2d", "bad annotation")
            continue
        if b is None:
            stats.dropped["degenerate box"] += 1
            continue
        out.append((index[cat], *b))
    return out


def find_label_file(src: Path, split: str) -> Path:
    """Locate the label JSON of a split under a BDD100K root."""
    for cand in (src / "labels" / "det_20" / f"det_{split}.json", src / "labels" / f"bdd100k_labels_images_{split}.json",
                 src / f"det_{split}.json", src / f"bdd100k_labels_images_{split}.json"):
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"BDD100K labels for '{split}' not found under {src} (expected labels/det_20/det_{split}.json)")


def convert_bdd100k(src: str | Path, out: str | Path, copy: bool = False, size=(1280, 720)) -> DatasetWriter:
    """Convert BDD100K's train and val detection labels."""
    src = Path(src)
    writer = DatasetWriter(out, "bdd100k", copy=copy)
    for split in ("train", "val"):
        path = find_label_file(src, split)
        items = load_json(path)
        if not isinstance(items, list):
            raise ValueError(f"{path}: expected a list of frames, got {type(items).__name__}")
        img_dir = src / "images" / "100k" / split
        for k, item in enumerate(items):
            img = img_dir / str(item.get("name", ""))
            if not item.get("name") or not img.exists():
                writer.stats.problem(f"{path}: frame [{k}] image {img} not found", "missing image")
                continue
            boxes = bdd_boxes(item, writer.index, *size, f"{path.name}[{k}]", writer.stats)
            writer.add(split, img, boxes, meta=item.get("attributes"))
    writer.finish()
    return writer
