"""KITTI 2D object detection (``training/label_2/*.txt`` + ``training/image_2/*.png``) -> YOLO.

A KITTI label line has 15 fields: ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y``.
The vague class ``Misc`` is dropped (a prompt cannot describe it, as in the paper). ``DontCare`` regions are kept as
ignore regions (``OUT/ignore/``): the official KITTI evaluation does not count detections inside them.
"""

from __future__ import annotations

from pathlib import Path

from .common import DatasetWriter, image_size, seeded_split, xyxy_to_yolo

CLASS_MAP = {"Car": 0, "Van": 1, "Truck": 2, "Pedestrian": 3, "Person_sitting": 4, "Cyclist": 5, "Tram": 6}
DROPPED = {"Misc"}
IGNORE = {"DontCare"}


def parse_kitti_line(line: str, where: str = "") -> tuple[str, float, float, float, float]:
    """Parse one KITTI label line into ``(type, x1, y1, x2, y2)``.

    Raises:
        ValueError: Naming ``where`` (``file:line``), e.g. ``label_2/000004.txt:7: expected 15 fields, got 8``.

    Examples:
        >>> parse_kitti_line("Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59")
        ('Car', 587.01, 173.33, 614.12, 200.12)
    """
    parts = line.split()
    if len(parts) not in (15, 16):  # 16 = with a detection score (result files)
        raise ValueError(f"{where}: expected 15 fields, got {len(parts)}")
    try:
        x1, y1, x2, y2 = (float(v) for v in parts[4:8])
    except ValueError as e:
        raise ValueError(f"{where}: non-numeric bbox in {line.strip()!r}") from e
    return parts[0], x1, y1, x2, y2


def kitti_boxes(lines: list[str], w: int, h: int, where: str, stats, ignore: list | None = None) -> list[tuple]:
    """Convert the lines of one KITTI label file to YOLO boxes; problems are counted in ``stats``; DontCare regions
    are appended to ``ignore`` (normalised cx cy w h) when a list is given."""
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            typ, x1, y1, x2, y2 = parse_kitti_line(line, f"{where}:{n}")
        except ValueError as e:
            stats.problem(str(e))
            continue
        if typ in DROPPED:
            stats.dropped[f"vague class {typ}"] += 1
            continue
        if typ in IGNORE:
            r = xyxy_to_yolo(x1, y1, x2, y2, w, h)
            if ignore is not None and r is not None:
                ignore.append(r)
                stats.ignored[typ] += 1
            elif ignore is None:
                stats.dropped[f"vague class {typ}"] += 1
            continue
        if typ not in CLASS_MAP:
            stats.problem(f"{where}:{n}: unknown class {typ!r}", "unknown class")
            continue
        b = xyxy_to_yolo(x1, y1, x2, y2, w, h)
        if b is None:
            stats.dropped["degenerate box"] += 1
            continue
        out.append((CLASS_MAP[typ], *b))
    return out


def convert_kitti(src: str | Path, out: str | Path, val_fraction: float = 0.2, seed: int = 0, copy: bool = False):
    """Convert KITTI's training set into a seeded train/val YOLO dataset.

    Args:
        src: KITTI root holding ``training/label_2`` and ``training/image_2`` (or those two folders directly).
        out: Output dataset root.
        val_fraction: Share of images in val (paper: 80:20).
        seed: Split seed.
        copy: Copy images instead of linking.

    Returns:
        (DatasetWriter): With ``stats``; ``OUT/data.yaml`` written.
    """
    src = Path(src)
    base = src / "training" if (src / "training").is_dir() else src
    labels, images = base / "label_2", base / "image_2"
    for d in (labels, images):
        if not d.is_dir():
            raise FileNotFoundError(f"KITTI folder not found: {d}")
    writer = DatasetWriter(out, "kitti", copy=copy)
    files = sorted(labels.glob("*.txt"))
    train, _ = seeded_split([f.stem for f in files], val_fraction, seed)
    for f in files:
        img = next((images / f"{f.stem}{ext}" for ext in (".png", ".jpg", ".jpeg") if (images / f"{f.stem}{ext}").exists()), None)
        if img is None:
            writer.stats.problem(f"{f}: image {images / (f.stem + '.png')} not found", "missing image")
            continue
        w, h = image_size(img)
        ignore = []
        boxes = kitti_boxes(f.read_text().splitlines(), w, h, f"label_2/{f.name}", writer.stats, ignore)
        writer.add("train" if f.stem in train else "val", img, boxes, ignore=ignore)
    writer.finish()
    return writer
