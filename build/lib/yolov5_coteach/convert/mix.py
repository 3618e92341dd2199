"""Ablation mixes of the paper, as derived datasets that link (never copy) images.

- ``fraction``: a seeded subset of the (pseudo-labelled) train images — "amount of unlabelled data";
- ``gt_fraction``: that share of train images use ground truth instead of pseudo labels — "mixing in GT".

Both come from one seeded permutation of the train images, so subsets are nested: the 60 % set is inside the
70 % set, and the 5 % ground-truth images are inside the 10 % ones, for a fair curve.
"""

from __future__ import annotations

import math
import os
import random
from pathlib import Path

import yaml

from ..noise import write_text_atomic

IMG_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}


def nested_order(stems: list[str], seed: int) -> list[str]:
    """A seeded permutation of the sorted stems; prefixes of it are the nested subsets."""
    order = sorted(stems)
    random.Random(seed).shuffle(order)
    return order


def mix_plan(stems: list[str], fraction: float = 1.0, gt_fraction: float = 0.0, seed: int = 0) -> dict[str, str]:
    """Which train images to keep and which label each uses.

    Args:
        stems: Train image stems.
        fraction: Share of train images kept, in (0, 1].
        gt_fraction: Share of *all* train images that use ground truth, in [0, 1]; the paper's pseudo/GT split.
        seed: Seed of the permutation.

    Returns:
        (dict): stem -> ``"gt"`` or ``"pseudo"`` for kept images.

    Examples:
        >>> plan = mix_plan([f"{i}" for i in range(10)], fraction=0.6, gt_fraction=0.2)
        >>> len(plan), sum(v == "gt" for v in plan.values())
        (6, 2)
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"--fraction must be in (0, 1], got {fraction}")
    if not 0.0 <= gt_fraction <= 1.0:
        raise ValueError(f"--gt-fraction must be in [0, 1], got {gt_fraction}")
    order = nested_order(stems, seed)
    n_keep = math.ceil(round(fraction * len(order), 9))
    n_gt = math.ceil(round(gt_fraction * len(order), 9))
    return {s: ("gt" if i < n_gt else "pseudo") for i, s in enumerate(order[:n_keep])}


def make_mix(pseudo_root: str | Path, gt_root: str | Path, out: str | Path, fraction=1.0, gt_fraction=0.0, seed=0,
             names: dict | None = None) -> Path:
    """Build a derived dataset from a pseudo-labelled root and a ground-truth root with the same train images.

    Both roots are YOLO datasets (``images/{train,val}``, ``labels/{train,val}``). Val always comes from the GT
    root. Returns the new ``data.yaml``.
    """
    pseudo_root, gt_root, out = Path(pseudo_root), Path(gt_root), Path(out)
    imgs = {p.stem: p for p in sorted((pseudo_root / "images" / "train").iterdir()) if p.suffix.lower() in IMG_EXTS}
    if not imgs:
        raise FileNotFoundError(f"no train images in {pseudo_root / 'images' / 'train'}")
    plan = mix_plan(list(imgs), fraction, gt_fraction, seed)
    for split in ("train", "val"):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
    for stem, kind in plan.items():
        src = imgs[stem]
        label_root = gt_root if kind == "gt" else pseudo_root
        lab = label_root / "labels" / "train" / f"{stem}.txt"
        text = lab.read_text() if lab.exists() else ""
        _link(src, out / "images" / "train" / src.name)
        write_text_atomic(out / "labels" / "train" / f"{stem}.txt", text)
    for src in sorted((gt_root / "images" / "val").iterdir()):
        if src.suffix.lower() in IMG_EXTS:
            _link(src, out / "images" / "val" / src.name)
            lab = gt_root / "labels" / "val" / f"{src.stem}.txt"
            write_text_atomic(out / "labels" / "val" / f"{src.stem}.txt", lab.read_text() if lab.exists() else "")
    if names is None:
        for y in (pseudo_root / "data.yaml", gt_root / "data.yaml"):
            if y.exists():
                names = yaml.safe_load(y.read_text())["names"]
                break
    data = {"path": str(out.resolve()), "train": "images/train", "val": "images/val", "names": names,
            "mix": {"fraction": fraction, "gt_fraction": gt_fraction, "seed": seed,
                    "n_train": len(plan), "n_gt": sum(v == "gt" for v in plan.values())}}
    write_text_atomic(out / "data.yaml", yaml.safe_dump(data, sort_keys=False))
    return out / "data.yaml"


def _link(src: Path, dst: Path) -> None:
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    os.symlink(Path(src).resolve(), dst)
