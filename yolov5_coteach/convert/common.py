"""Shared pieces of the converters: box conversion, a dataset writer that links images, counts and a summary."""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ..noise import format_yolo_line, write_text_atomic
from ..resources import find_config


class DatasetNotFoundError(FileNotFoundError):
    """A dataset is not on disk (and could not be fetched); the message says how to get it."""


def xyxy_to_yolo(x1: float, y1: float, x2: float, y2: float, w: int, h: int, min_size: float = 1.0):
    """Clip a pixel ``xyxy`` box to a ``w``×``h`` image and return normalised ``(cx, cy, bw, bh)``.

    Args:
        x1, y1, x2, y2: Box corners in pixels (may lie outside the image).
        w, h: Image size in pixels.
        min_size: Boxes narrower or shorter than this many pixels after clipping are degenerate.

    Returns:
        (tuple | None): ``(cx, cy, bw, bh)`` in [0, 1], or None for a degenerate box.

    Examples:
        >>> xyxy_to_yolo(-10, 20, 110, 60, 200, 100)  # clipped to x 0..110
        (0.275, 0.4, 0.55, 0.4)
    """
    x1, x2 = sorted((min(max(float(x1), 0.0), w), min(max(float(x2), 0.0), w)))
    y1, y2 = sorted((min(max(float(y1), 0.0), h), min(max(float(y2), 0.0), h)))
    if x2 - x1 < min_size or y2 - y1 < min_size:
        return None
    return ((x1 + x2) / 2 / w, (y1 + y2) / 2 / h, (x2 - x1) / w, (y2 - y1) / h)


def load_class_yaml(name: str) -> dict:
    """The project's data yaml for ``name`` (``data/<name>.yaml``, shipped in the package): names and prompts."""
    p = find_config(name, "data")
    if p is None:
        raise FileNotFoundError(f"no built-in data yaml {name!r}")
    return yaml.safe_load(p.read_text())


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image from its header, EXIF orientation applied as Ultralytics does."""
    from PIL import Image, ImageOps

    with Image.open(path) as im:
        w, h = im.size
        try:
            if ImageOps.exif_transpose(im).size != (w, h):  # rotated 90/270 by EXIF
                w, h = h, w
        except Exception:
            pass
    return w, h


@dataclass
class ConversionStats:
    """Counts of a conversion, printed as a summary."""

    images: Counter = field(default_factory=Counter)  # per split
    boxes: Counter = field(default_factory=Counter)  # per class name
    dropped: Counter = field(default_factory=Counter)  # per reason
    ignored: Counter = field(default_factory=Counter)  # ignore regions written, per source (DontCare, crowd, ...)
    groups: Counter = field(default_factory=Counter)  # images per split/group, e.g. 'val/fog' for ACDC
    problems: list = field(default_factory=list)  # 'file:line: message'

    def problem(self, msg: str, reason: str = "bad line") -> None:
        """Record a skipped item with its message."""
        self.problems.append(msg)
        self.dropped[reason] += 1

    def summary(self) -> str:
        """Human-readable summary."""
        lines = [f"images: {dict(self.images)}", f"boxes per class: {dict(self.boxes)}", f"dropped: {dict(self.dropped)}"]
        if self.ignored:
            lines.append(f"ignore regions: {dict(self.ignored)}")
        if self.groups:
            lines.append(f"images per group: {dict(sorted(self.groups.items()))}")
        lines += [f"WARNING {p}" for p in self.problems[:50]]
        if len(self.problems) > 50:
            lines.append(f"... and {len(self.problems) - 50} more problems")
        return "\n".join(lines)


class DatasetWriter:
    """Write a YOLO dataset: images linked (or copied), labels written atomically, ``data.yaml`` last.

    Args:
        out (Path): Dataset root.
        dataset (str): Name of the project's data yaml (``kitti``, ``bdd100k``, ``acdc``) for class order and prompts,
            or None with explicit ``names``.
        copy (bool): Copy images instead of linking them.
    """

    def __init__(self, out: str | Path, dataset: str | None = None, names: dict | None = None, copy: bool = False):
        """Resolve the class list and prepare the output folder."""
        self.out = Path(out)
        self.meta = load_class_yaml(dataset) if dataset else {"names": names}
        self.names = {int(k): v for k, v in self.meta["names"].items()}
        self.index = {v: k for k, v in self.names.items()}
        self.copy = copy
        self.stats = ConversionStats()
        self.extra: dict = {}  # per-image metadata (e.g. ACDC condition), written to OUT/meta.json

    def add(self, split: str, image: Path, boxes: list[tuple[int, float, float, float, float]], meta=None,
            ignore: list[tuple[float, float, float, float]] | None = None) -> None:
        """Add one image of ``split`` with normalised YOLO boxes and (optionally) its ignore regions.

        Ignore regions (KITTI DontCare, BDD100K's ignored classes and crowds, COCO/ACDC ``iscrowd``) are written to the
        sidecar ``OUT/ignore/{split}/<stem>.txt``, one normalised ``cx cy w h`` per line: never training targets, and
        ``yolov5_coteach.evaluate`` does not count detections inside them as false positives.
        """
        image = Path(image)
        dst = self.out / "images" / split / image.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.is_symlink() or dst.exists():
            dst.unlink()
        if self.copy:
            shutil.copy2(image, dst)
        else:
            os.symlink(image.resolve(), dst)
        write_text_atomic(self.out / "labels" / split / f"{image.stem}.txt", "".join(format_yolo_line(*b) + "\n" for b in boxes))
        side = self.out / "ignore" / split / f"{image.stem}.txt"
        if ignore:
            write_text_atomic(side, "".join(" ".join(f"{v:.6f}" for v in r) + "\n" for r in ignore))
        elif side.exists():
            side.unlink()
        self.stats.images[split] += 1
        for b in boxes:
            self.stats.boxes[self.names[b[0]]] += 1
        if meta:
            self.extra[f"{split}/{image.stem}"] = meta

    def finish(self, splits=("train", "val")) -> Path:
        """Write ``data.yaml`` (and ``meta.json``); returns its path."""
        data = {"path": str(self.out.resolve()), **{s: f"images/{s}" for s in splits}, "names": self.names}
        if "prompts" in self.meta:
            data["prompts"] = self.meta["prompts"]
        if self.extra:
            write_text_atomic(self.out / "meta.json", json.dumps(self.extra))
        p = self.out / "data.yaml"
        write_text_atomic(p, yaml.safe_dump(data, sort_keys=False))
        return p


def seeded_split(stems: list[str], val_fraction: float, seed: int) -> tuple[set[str], set[str]]:
    """Seeded train/val split of sorted ids (the same ids and seed give the same split on every machine)."""
    import random

    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"--val-fraction must be in [0, 1), got {val_fraction}")
    ids = sorted(stems)
    random.Random(seed).shuffle(ids)
    n_val = round(len(ids) * val_fraction)
    return set(ids[n_val:]), set(ids[:n_val])
