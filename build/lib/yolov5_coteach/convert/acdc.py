"""ACDC (adverse conditions: fog, night, rain, snow) detection annotations -> YOLO.

ACDC ships its boxes as COCO-style JSON files in ``gt_detection/`` and images in ``rgb_anon/{condition}/{split}/``.
Every ``*.json`` below ``gt_detection`` whose path names a split (``train``/``val``) is read; its ``file_name``
entries are resolved against ``rgb_anon`` (as given, or by file name inside ``rgb_anon/{condition}/{split}``). The
condition of each image (from the JSON's path or the image path) is kept in ``OUT/meta.json`` so results can be
split by condition.
"""

from __future__ import annotations

import re
from pathlib import Path

from .coco import coco_boxes_per_image, load_json
from .common import DatasetWriter

CONDITIONS = ("fog", "night", "rain", "snow")
ALIASES = {"motorbike": "motorcycle", "bike": "bicycle", "pedestrian": "person"}


def condition_of(path: str) -> str | None:
    """The ACDC condition named in a path, e.g. ``condition_of("gt_detection/fog/train.json") == "fog"``."""
    m = re.search(r"(?<![a-z])(fog|night|rain|snow)(?![a-z])", str(path).lower())
    return m.group(1) if m else None


def split_of(path: str) -> str | None:
    """``train`` or ``val`` named in a path, else None (test files have no public boxes)."""
    m = re.search(r"(?<![a-z])(train|val)(?![a-z])", str(path).lower())
    return m.group(1) if m else None


def convert_acdc(src: str | Path, out: str | Path, copy: bool = False) -> DatasetWriter:
    """Convert ACDC's train and val detection annotations of all four conditions."""
    src = Path(src)
    det, rgb = src / "gt_detection", src / "rgb_anon"
    for d in (det, rgb):
        if not d.is_dir():
            raise FileNotFoundError(f"ACDC folder not found: {d}")
    writer = DatasetWriter(out, "acdc", copy=copy)
    index = dict(writer.index)
    index.update({a: writer.index[b] for a, b in ALIASES.items() if b in writer.index})
    jsons = [p for p in sorted(det.rglob("*.json")) if split_of(str(p.relative_to(det)))]
    if not jsons:
        raise FileNotFoundError(f"no train/val detection JSON found under {det}")
    for path in jsons:
        split = split_of(str(path.relative_to(det)))
        for im, boxes in coco_boxes_per_image(load_json(path), index, str(path), writer.stats).values():
            fn = im["file_name"]
            cond = condition_of(fn) or condition_of(str(path.relative_to(det)))
            img = rgb / fn
            if not img.exists() and cond:
                hits = list((rgb / cond / split).rglob(Path(fn).name))
                img = hits[0] if hits else img
            if not img.exists():
                writer.stats.problem(f"{path}: image {fn} not found under {rgb}", "missing image")
                continue
            writer.add(split, img, boxes, meta={"condition": cond})
    writer.finish()
    return writer
