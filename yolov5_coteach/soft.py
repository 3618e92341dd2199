"""Soft distillation (the paper's "Soft Distillation" baseline, ``--mode soft``): one detector trained on the teacher's
*auto labels* with its per-class scores as soft class targets (Hinton et al. 2015, applied per box).

The labeller writes every train image's auto labels to ``auto_labels/<split>/<stem>.npz`` beside ``labels/``
(``labeller.py``: ``boxes`` (K, 4) normalised cx cy w h, ``scores`` (K, C) per-class scores). Here:

1. ``SoftLabelDataset`` replaces each train image's labels by its auto labels whose best score is at least
   ``soft_min_score`` (default 0.1: the long tail of near-zero boxes is background, and a box target must exist to
   assign anchors to it). Each row's class column becomes ``[argmax class, score_1 … score_C]``, so the scores ride
   through mosaic, mixup, affine, flips and crops with their own box (every transform indexes ``cls`` row-wise);
2. ``split_soft_scores`` (the trainer's ``preprocess_batch``) splits them back: ``batch["cls"]`` (N, 1) keeps the
   arg-max class (the assigners need one class per box) and ``batch["soft_scores"]`` (N, C) the teacher's scores;
3. the loss families use the scores as the classification target of each positive instead of the one-hot label:
   anchor-free, ``target = alignment × scores`` (so the box terms are weighted by the teacher's summed score: a box
   the teacher barely believes barely moves the regression); anchor head, BCE of the class logits against the
   scores, and its objectness target (upstream: the IoU) scaled by the teacher's best score. With one-hot scores
   both equal plain training exactly.

An image without an auto-label file is trained on its pseudo labels with one-hot scores (and counted).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from .compat import LOGGER, xywh2xyxy, xyxy2xywh
from .ignore_regions import IgnoreRegionDataset


def auto_label_path_of(im_file: str | Path) -> Path:
    """The auto-label file of an image: the last ``/images/`` becomes ``/auto_labels/``, suffix ``.npz``."""
    s = str(im_file)
    a, b = f"{os.sep}images{os.sep}", f"{os.sep}auto_labels{os.sep}"
    return Path(b.join(s.rsplit(a, 1)) if a in s else s).with_suffix(".npz")


def read_auto_labels(path: Path, nc: int, min_score: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (K, 4) normalised cx cy w h and scores (K, nc) float32 of one auto-label file, best score ≥ ``min_score``.

    Raises ``ValueError`` naming the file for a wrong number of classes or inconsistent arrays.
    """
    with np.load(path) as z:
        boxes, scores = np.asarray(z["boxes"], np.float32).reshape(-1, 4), np.asarray(z["scores"], np.float32)
    scores = scores.reshape(len(boxes), -1) if len(boxes) else scores.reshape(0, nc)
    if scores.shape != (len(boxes), nc):
        raise ValueError(f"{path}: scores have shape {scores.shape}, expected ({len(boxes)}, {nc}) for nc={nc}")
    keep = scores.max(1, initial=0.0) >= min_score if len(boxes) else np.zeros(0, bool)
    b = boxes[keep]
    # clip to the image as the label cache does for txt labels (a box partly outside would break the transforms)
    b = xyxy2xywh(np.clip(xywh2xyxy(b), 0.0, 1.0)).astype(np.float32)
    ok = (b[:, 2] > 0) & (b[:, 3] > 0)
    return b[ok], np.clip(scores[keep][ok], 0.0, 1.0)


def soft_rows(scores: np.ndarray) -> np.ndarray:
    """(K, 1 + C) class rows ``[argmax, scores…]`` (the layout the dataset carries through augmentation)."""
    return np.concatenate([scores.argmax(1)[:, None].astype(np.float32), scores], 1).astype(np.float32)


def split_soft_scores(batch: dict, nc: int) -> dict:
    """Split ``cls`` (N, 1 + C) into ``cls`` (N, 1) and ``soft_scores`` (N, C); a (N, 1) ``cls`` gets one-hot scores.

    Examples:
        >>> b = split_soft_scores({"cls": torch.tensor([[1.0, 0.2, 0.7]])}, 2)
        >>> b["cls"].tolist(), b["soft_scores"].tolist()
        ([[1.0]], [[0.2, 0.7]])
    """
    cls = batch["cls"]
    if cls.ndim == 2 and cls.shape[1] == 1 + nc:
        batch["soft_scores"] = cls[:, 1:].float()
        batch["cls"] = cls[:, :1]
    else:
        c = cls.view(-1).long()
        batch["soft_scores"] = torch.nn.functional.one_hot(c.clamp(0, nc - 1), nc).float().to(cls.device)
        batch["cls"] = cls.view(-1, 1)
    return batch


class SoftLabelDataset(IgnoreRegionDataset):
    """Train split on the teacher's auto labels with per-class score rows (module docstring). Ignore regions still
    apply (their rows get class ``-1`` in every column)."""

    soft_min_score = 0.1

    def load_regions(self) -> None:
        """Ignore regions as the parent does, and every image's auto labels (read once)."""
        super().load_regions()
        nc = len(self.data["names"])
        self.auto, missing, bad = {}, 0, 0
        for lb in self.labels:
            f = lb["im_file"]
            p = auto_label_path_of(f)
            if not p.is_file():
                missing += 1
                continue
            try:
                self.auto[f] = read_auto_labels(p, nc, self.soft_min_score)
            except (ValueError, KeyError, OSError) as e:
                bad += 1
                LOGGER.warning(f"{self.prefix}skipping auto labels (trained on its pseudo labels instead): {p}: {e}")
        self.auto_missing, self.auto_bad = missing, bad
        if self.labels and not self.auto:
            raise FileNotFoundError(
                f"--mode soft: no auto labels for any train image (looked for e.g. "
                f"{auto_label_path_of(self.labels[0]['im_file'])}); label the dataset with label_owlv2.py, which writes "
                f"auto_labels/ next to labels/")
        LOGGER.info(f"{self.prefix}soft distillation: auto labels for {len(self.auto)} of {len(self.labels)} images"
                    f"{f', {missing} without an auto-label file (pseudo labels, one-hot)' if missing else ''}")

    def update_labels_info(self, label: dict) -> dict:
        """Swap in the auto labels as ``[argmax, scores…]`` rows; images without them get one-hot rows."""
        nc = len(self.data["names"])
        auto = self.auto.get(label.get("im_file"))
        if auto is not None:
            boxes, scores = auto
            label["bboxes"], label["cls"] = boxes.copy(), soft_rows(scores)
            label["segments"], label["keypoints"] = [], None
        else:
            c = label["cls"].reshape(-1).astype(np.int64)
            label["cls"] = soft_rows(np.eye(nc, dtype=np.float32)[c]) if len(c) else np.zeros((0, 1 + nc), np.float32)
        return super().update_labels_info(label)


