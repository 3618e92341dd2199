"""KITTI from Ultralytics' YOLO-format archive → the paper's 7 classes (``misc`` dropped, ids remapped by name).

Ultralytics publishes KITTI's training set as ``kitti.zip`` (5,985 train / 1,496 val images, the paper's 80:20
proportion; 8 classes ``car van truck pedestrian person_sitting cyclist tram misc``). This converter reads that
archive, or a folder it was unpacked to, and writes our KITTI dataset (``data/kitti.yaml``: Car … Tram, prompts).
It is also ``data/kitti.yaml``'s ``download:`` step, so ``train-coteach --data kitti.yaml`` fetches it for an online
user. The raw-KITTI converter (``convert kitti``) stays for the official ``data_object_*`` zips.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

from ..noise import read_label_file
from .common import DatasetNotFoundError, DatasetWriter

ULTRALYTICS_KITTI_URL = "https://github.com/ultralytics/assets/releases/download/v0.0.0/kitti.zip"
ULTRALYTICS_NAMES = ("car", "van", "truck", "pedestrian", "person_sitting", "cyclist", "tram", "misc")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def class_id_map(src_names, dst_names) -> dict[int, int]:
    """Source class id → our id, matched by lower-cased name; source classes we do not have are absent (dropped).

    Examples:
        >>> class_id_map(["car", "misc", "tram"], {0: "Car", 1: "Tram"})
        {0: 0, 2: 1}
    """
    ours = {str(v).lower(): int(k) for k, v in dict(dst_names).items()}
    return {i: ours[n.lower()] for i, n in enumerate(src_names) if n.lower() in ours}


def _find_root(folder: Path) -> Path:
    """The folder holding ``images/train`` and ``labels/train`` (the archive's top folder, or ``folder`` itself)."""
    for cand in (folder, *sorted(p for p in folder.iterdir() if p.is_dir())):
        if (cand / "images" / "train").is_dir() and (cand / "labels" / "train").is_dir():
            return cand
    raise FileNotFoundError(f"{folder}: no images/train and labels/train inside (not Ultralytics' KITTI layout)")


def convert_kitti_yolo(src: str | Path, out: str | Path, copy: bool = False) -> DatasetWriter:
    """Convert Ultralytics' KITTI (``kitti.zip`` or its unpacked folder) into our 7-class KITTI dataset.

    Args:
        src: The archive (unpacked next to itself, into ``<src stem>/``) or the unpacked folder.
        out: Output dataset root (``OUT/data.yaml`` written last).
        copy: Copy images instead of linking them.

    Returns:
        (DatasetWriter): With ``stats`` (``dropped['misc']`` counts the removed boxes).
    """
    src = Path(src)
    if src.is_file() and zipfile.is_zipfile(src):
        dest = src.with_suffix("")
        if not dest.is_dir():
            with zipfile.ZipFile(src) as z:
                z.extractall(dest.with_name(dest.name + ".partial"))
            dest.with_name(dest.name + ".partial").rename(dest)  # a killed unzip leaves only the .partial folder
        src = dest
    if not src.is_dir():
        raise FileNotFoundError(f"KITTI (Ultralytics' YOLO format) not found: {src}")
    root = _find_root(src)
    writer = DatasetWriter(out, "kitti", copy=copy)
    id_map = class_id_map(ULTRALYTICS_NAMES, writer.names)
    for split in ("train", "val"):
        img_dir, lab_dir = root / "images" / split, root / "labels" / split
        if not img_dir.is_dir():
            continue
        for img in sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            lab = lab_dir / f"{img.stem}.txt"
            boxes, warnings = read_label_file(lab, len(ULTRALYTICS_NAMES)) if lab.is_file() else ([], [])
            for w in warnings:
                writer.stats.problem(w)
            kept = []
            for c, *xywh in boxes:
                if c in id_map:
                    kept.append((id_map[c], *xywh))
                else:
                    writer.stats.dropped[ULTRALYTICS_NAMES[c]] += 1
            writer.add(split, img, kept)
    writer.finish()
    return writer


def download(dest: str | Path) -> Path:
    """``data/kitti.yaml``'s ``download:`` step: fetch Ultralytics' archive next to ``dest`` and convert it there.

    Offline (``YOLO_OFFLINE=1`` or no connection) it raises ``DatasetNotFoundError`` saying how to get KITTI.
    """
    from ultralytics.utils import is_online
    from ultralytics.utils.downloads import safe_download

    dest = Path(dest)
    if not is_online():
        raise DatasetNotFoundError(
            f"KITTI is not at {dest} and this machine is offline. Get it with one of:\n"
            f"  online:                      train-coteach --data kitti.yaml   (downloads {ULTRALYTICS_KITTI_URL})\n"
            f"  Ultralytics' kitti.zip here: python -m yolov5_coteach.convert kitti-yolo --src kitti.zip --out {dest}\n"
            f"  the official KITTI zips:     python -m yolov5_coteach.convert kitti --src /data/kitti --out {dest}\n"
            f"  then: train-coteach --data {dest / 'data.yaml'}"
        )
    archive = dest.parent / "kitti_ultralytics.zip"
    if not archive.is_file():
        safe_download(ULTRALYTICS_KITTI_URL, file=archive, unzip=False)
    w = convert_kitti_yolo(archive, dest)
    print(w.stats.summary())
    return dest
