"""Shared helper: a full-size OWLv2-base/16 at 960 px with random weights, saved locally (no hub access)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def make_owlv2_base(d: Path, image_size: int = 960) -> Path:
    """Save an OWLv2-base-patch16 architecture (random weights) and an in-memory CLIP tokenizer to ``d``."""
    from yolov5_coteach.owl_offline import save_random_owlv2

    return save_random_owlv2(d, image_size=image_size, tiny=False)


def driving_frames(n: int, w: int = 1242, h: int = 375, seed: int = 0) -> list[np.ndarray]:
    """KITTI-sized synthetic RGB frames (the demo's scene generator, stretched)."""
    import cv2

    from yolov5_coteach.demo import make_scene

    rng = np.random.default_rng(seed)
    return [cv2.resize(make_scene(rng, 256)[0], (w, h))[..., ::-1].copy() for _ in range(n)]
