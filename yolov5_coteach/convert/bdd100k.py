"""BDD100K detection labels -> YOLO, on its official train/val split.

Two label layouts are read: the 2020 detection files ``labels/det_20/det_{train,val}.json`` and the older
``labels/bdd100k_labels_images_{train,val}.json``. Both are lists of ``{"name", "attributes", "labels": [{"category",
"attributes", "box2d": {"x1", "y1", "x2", "y2"}}]}``; images are 1280×720 (``images/100k/{train,val}``). The images
and labels archives unpack to separate folders: give their roots with ``images=`` / ``labels=`` (CLI ``--images``,
``--labels``), or one ``src`` holding both. As the official toolkit: box corners are inclusive pixels (width
``x2 − x1 + 1``); ``other person``, ``other vehicle`` and ``trailer`` are ignored classes and ``crowd`` boxes are
ignore regions (``OUT/ignore/``), never background; old names are aliased. ``attributes`` (weather, scene, time of
day) are kept in ``OUT/meta.json``.
"""

from __future__ import annotations

from pathlib import Path

from .coco import load_json
from .common import DatasetWriter, xyxy_to_yolo

# older category names -> the detection classes of data/bdd100k.yaml (the toolkit's own name mapping)
ALIASES = {"person": "pedestrian", "motor": "motorcycle", "bike": "bicycle", "caravan": "car", "van": "car"}
IGNORED_CLASSES = {"other person", "other vehicle", "trailer"}  # the toolkit's ignored mapping: ignore regions


def bdd_boxes(item: dict, index: dict[str, int], w: int, h: int, where: str, stats,
              ignore: list | None = None) -> list[tuple]:
    """YOLO boxes of one BDD100K frame record; ignored classes and crowds go to ``ignore`` (normalised cx cy w h);
    non-detection categories (lanes, areas) are dropped."""
    out = []
    for n, lab in enumerate(item.get("labels") or []):
        cat = ALIASES.get(lab.get("category"), lab.get("category"))
        if "box2d" not in lab:
            continue  # poly2d lanes and drivable areas in the old format
        crowd = bool((lab.get("attributes") or {}).get("crowd"))
        if cat not in index and cat not in IGNORED_CLASSES:
            stats.dropped[f"class {cat}"] += 1
            continue
        try:
            b2 = lab["box2d"]
            b = xyxy_to_yolo(b2["x1"], b2["y1"], float(b2["x2"]) + 1, float(b2["y2"]) + 1, w, h)  # inclusive corners
        except (KeyError, TypeError, ValueError):
            stats.problem(f"{where}: labels[{n}] has a bad box2d", "bad annotation")
            continue
        if b is None:
            stats.dropped["degenerate box"] += 1
            continue
        if cat in IGNORED_CLASSES or crowd:
            if ignore is not None:
                ignore.append(b)
            stats.ignored["crowd" if crowd else cat] += 1
            continue
        out.append((index[cat], *b))
    return out


def find_label_file(src: Path, split: str) -> Path:
    """Locate the label JSON of a split under a BDD100K root."""
    for cand in (src / "labels" / "det_20" / f"det_{split}.json", src / "labels" / f"bdd100k_labels_images_{split}.json",
                 src / "det_20" / f"det_{split}.json", src / f"det_{split}.json",
                 src / f"bdd100k_labels_images_{split}.json"):
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"BDD100K labels for '{split}' not found under {src} (expected labels/det_20/det_{split}.json)")


def convert_bdd100k(src: str | Path | None, out: str | Path, copy: bool = False, size=(1280, 720),
                    images: str | Path | None = None, labels: str | Path | None = None) -> DatasetWriter:
    """Convert BDD100K's train and val detection labels.

    Args:
        src: Root holding both ``images/100k`` and ``labels`` (or None with ``images`` and ``labels``).
        out: Output dataset root.
        copy: Copy images instead of linking them.
        size: Frame size (BDD100K's are all 1280×720).
        images: Root of the images archive (holding ``100k/{train,val}``, or ``images/100k/...``).
        labels: Root of the labels archive (holding ``det_20/`` or the older files).
    """
    if src is None and (images is None or labels is None):
        raise ValueError("BDD100K: give --src, or both --images and --labels")
    img_root = Path(images) if images is not None else Path(src) / "images"
    if (img_root / "images" / "100k").is_dir():
        img_root = img_root / "images"
    lab_root = Path(labels) if labels is not None else Path(src)
    writer = DatasetWriter(out, "bdd100k", copy=copy)
    for split in ("train", "val"):
        path = find_label_file(lab_root, split)
        items = load_json(path)
        if not isinstance(items, list):
            raise ValueError(f"{path}: expected a list of frames, got {type(items).__name__}")
        img_dir = img_root / "100k" / split
        for k, item in enumerate(items):
            img = img_dir / str(item.get("name", ""))
            if not item.get("name") or not img.exists():
                writer.stats.problem(f"{path}: frame [{k}] image {img} not found", "missing image")
                continue
            ignore = []
            boxes = bdd_boxes(item, writer.index, *size, f"{path.name}[{k}]", writer.stats, ignore)
            writer.add(split, img, boxes, meta=item.get("attributes"), ignore=ignore)
    writer.finish()
    return writer
