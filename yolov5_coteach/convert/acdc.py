"""ACDC (adverse conditions: fog, night, rain, snow) detection annotations -> YOLO.

ACDC ships its boxes as COCO-style JSON in ``gt_detection/`` and images in ``rgb_anon/{condition}/{split}/``. The
official folder holds the combined ``instancesonly_{train,val}_gt_detection.json`` *and* per-condition copies
(``{fog,night,rain,snow}/instancesonly_{cond}_{split}_gt_detection.json``); ``gt_detection_trainval_ref.zip`` adds
``instancesonly_{split}_gt_ref_detection.json`` for the clear-weather reference images (``…/train_ref/…_ref_anon.png``).
One consistent set is read (``annotation_files``): the combined files where present, else the per-condition ones,
each image once (de-duplicated by file name); the reference files only with ``with_ref``, as their own splits
``train_ref``/``val_ref`` (never mixed into the adverse-weather splits). ``iscrowd`` boxes become ignore regions. The
condition of each image is kept in ``OUT/meta.json`` and counted per split (``val/fog`` …), as the paper reports ACDC.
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


def annotation_files(det: Path, with_ref: bool = False) -> list[tuple[str, Path]]:
    """``(split, json)`` pairs to read: one consistent set, never a combined file and its per-condition copies.

    Examples (names as ACDC ships them): ``instancesonly_train_gt_detection.json`` (combined, used if present),
    ``fog/instancesonly_fog_train_gt_detection.json`` (per condition, else), ``instancesonly_val_gt_ref_detection.json``
    (reference images, split ``val_ref``, only ``with_ref``).
    """
    files = sorted(det.rglob("*.json"))
    ref = [p for p in files if "_ref" in p.name]
    main = [p for p in files if "_ref" not in p.name and split_of(p.name)]
    out = []
    for split in ("train", "val"):
        of_split = [p for p in main if split_of(p.name) == split]
        combined = [p for p in of_split if condition_of(p.name) is None and condition_of(str(p.relative_to(det))) is None]
        out += [(split, p) for p in (combined or of_split)]
        if with_ref:
            out += [(f"{split}_ref", p) for p in ref if split_of(p.name) == split]
    return out


def convert_acdc(src: str | Path, out: str | Path, copy: bool = False, with_ref: bool = False) -> DatasetWriter:
    """Convert ACDC's train and val detection annotations of all four conditions (see the module docstring)."""
    src = Path(src)
    det, rgb = src / "gt_detection", src / "rgb_anon"
    for d in (det, rgb):
        if not d.is_dir():
            raise FileNotFoundError(f"ACDC folder not found: {d}")
    writer = DatasetWriter(out, "acdc", copy=copy)
    index = dict(writer.index)
    index.update({a: writer.index[b] for a, b in ALIASES.items() if b in writer.index})
    pairs = annotation_files(det, with_ref)
    if not pairs:
        raise FileNotFoundError(f"no train/val detection JSON found under {det}")
    seen: set[tuple[str, str]] = set()
    for split, path in pairs:
        base = split.split("_")[0]
        for im, boxes, ignore in coco_boxes_per_image(load_json(path), index, str(path), writer.stats, True).values():
            fn = im["file_name"]
            if (split, Path(fn).name) in seen:
                writer.stats.dropped["duplicate image"] += 1
                continue
            seen.add((split, Path(fn).name))
            cond = condition_of(fn) or condition_of(str(path.relative_to(det)))
            img = rgb / fn
            if not img.exists() and cond:
                hits = list((rgb / cond / (f"{base}_ref" if split.endswith("_ref") else base)).rglob(Path(fn).name))
                img = hits[0] if hits else img
            if not img.exists():
                writer.stats.problem(f"{path}: image {fn} not found under {rgb}", "missing image")
                continue
            writer.add(split, img, boxes, meta={"condition": cond}, ignore=ignore)
            writer.stats.groups[f"{split}/{cond}"] += 1
    writer.finish(tuple(dict.fromkeys(s for s, _ in pairs)))
    return writer
