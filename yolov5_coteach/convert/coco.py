"""COCO-style detection JSON -> YOLO (used directly, and by the ACDC converter)."""

from __future__ import annotations

import json
from pathlib import Path

from .common import DatasetWriter, xyxy_to_yolo


def load_json(path: str | Path):
    """Read a JSON file; malformed JSON raises ``ValueError`` naming the file, line and column."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}:{e.lineno}:{e.colno}: malformed JSON: {e.msg}") from e


def coco_boxes_per_image(coco: dict, name_to_index: dict[str, int], where: str, stats, with_ignore: bool = False):
    """Group a COCO dict's annotations into YOLO boxes per image.

    Args:
        coco (dict): With ``images`` (id, file_name, width, height), ``annotations`` (image_id, category_id,
            bbox = [x, y, w, h] in pixels, optional iscrowd) and ``categories`` (id, name).
        name_to_index (dict): Category name -> our class index; other categories are dropped and counted.
        where (str): File name for messages.
        stats (ConversionStats): Counts.

    Returns:
        (dict): image id -> (image record, list of YOLO boxes), or with ``with_ignore`` -> (record, boxes, ignore
            regions): ``iscrowd`` boxes of our classes as normalised cx cy w h (not targets, not background).
    """
    for key in ("images", "annotations", "categories"):
        if key not in coco:
            raise ValueError(f"{where}: not a COCO detection file, missing key '{key}'")
    cats = {c["id"]: c["name"] for c in coco["categories"]}
    out = {im["id"]: (im, [], []) for im in coco["images"]}
    for n, a in enumerate(coco["annotations"]):
        rec = out.get(a.get("image_id"))
        if rec is None:
            stats.problem(f"{where}: annotations[{n}] refers to unknown image_id {a.get('image_id')}", "unknown image")
            continue
        name = cats.get(a.get("category_id"))
        if name not in name_to_index:
            stats.dropped[f"class {name}"] += 1
            continue
        try:
            x, y, w, h = (float(v) for v in a["bbox"])
        except (KeyError, TypeError, ValueError):
            stats.problem(f"{where}: annotations[{n}] has no valid bbox", "bad annotation")
            continue
        b = xyxy_to_yolo(x, y, x + w, y + h, rec[0]["width"], rec[0]["height"])
        if a.get("iscrowd"):
            if with_ignore and b is not None:
                rec[2].append(b)
                stats.ignored["crowd"] += 1
            else:
                stats.dropped["crowd"] += 1
            continue
        if b is None:
            stats.dropped["degenerate box"] += 1
            continue
        rec[1].append((name_to_index[name], *b))
    return out if with_ignore else {k: v[:2] for k, v in out.items()}


def convert_coco(jsons: dict[str, Path], image_dir: Path, out: Path, names: dict | None = None, dataset=None,
                 copy: bool = False, aliases: dict | None = None) -> DatasetWriter:
    """Convert COCO JSON files (one per split) to a YOLO dataset.

    Args:
        jsons: split -> JSON path, e.g. ``{"train": ..., "val": ...}``.
        image_dir: Folder the JSONs' ``file_name`` are relative to.
        out: Output root.
        names: Our class names (index -> name) when ``dataset`` is None; default: the JSON's categories in id order.
        dataset: Name of a project data yaml giving class order and prompts.
        copy: Copy images instead of linking.
        aliases: Category name -> our class name (e.g. ``{"motor": "motorcycle"}``).
    """
    first = load_json(next(iter(jsons.values())))
    if dataset is None and names is None:
        names = {i: c["name"] for i, c in enumerate(sorted(first["categories"], key=lambda c: c["id"]))}
    writer = DatasetWriter(out, dataset, names=names, copy=copy)
    index = dict(writer.index)
    for src_name, ours in (aliases or {}).items():
        index[src_name] = writer.index[ours]
    for split, path in jsons.items():
        coco = first if path == next(iter(jsons.values())) else load_json(path)
        for im, boxes, ignore in coco_boxes_per_image(coco, index, str(path), writer.stats, True).values():
            img = Path(image_dir) / im["file_name"]
            if not img.exists():
                writer.stats.problem(f"{path}: image {img} not found", "missing image")
                continue
            writer.add(split, img, boxes, ignore=ignore)
    writer.finish(tuple(jsons))
    return writer
