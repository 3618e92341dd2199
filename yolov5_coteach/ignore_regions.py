"""Ignore regions in training: KITTI DontCare, BDD100K ignored classes and crowds, COCO/ACDC ``iscrowd`` (issue 16).

The converters write each image's ignore regions to a sidecar next to its labels (``<root>/ignore/<split>/<stem>.txt``,
one normalised ``cx cy w h`` per line). Such a region holds objects nobody boxed, so teaching it as background would
punish the detector for finding them. In training:

1. ``IgnoreRegionDataset`` (a ``YOLODataset``) appends the regions to an image's labels as rows of class ``-1``, so
   mosaic, mixup, affine, flips and crops move, clip and drop them exactly like boxes;
2. ``split_ignore_rows`` (called by the trainer's ``preprocess_batch``) takes them out of the batch's targets into
   ``batch["ignore_bboxes"]`` / ``batch["ignore_batch_idx"]``, so no loss, plot or assigner ever sees class ``-1``;
3. the loss families remove every background anchor (anchor-free head) or cell (anchor head, objectness) whose
   centre lies inside a region from the background term (``points_in_regions``); positives are untouched.

Evaluation honours the same sidecars (``evaluate.IgnoreRegionValidator``).

The *ignore band* (``ignore_band.py``) is a second kind of region, in its own sidecars
(``<root>/ignore_band/<split>/<stem>.txt``, same format): places where the teacher half-saw an object the labels lack.
Its rows are class ``-2`` (``BAND_CLASS``) and leave the background term like the others, but unlike a DontCare
region a band region may hold an object the pair then mines (``mining.py`` skips only class ``-1`` regions):
``batch["ignore_kind"]`` keeps each region's class. Training reads the band; evaluation does not.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from .compat import LOGGER, YOLODataset, xywh2xyxy

IGNORE_CLASS = -1
BAND_CLASS = -2  # an ignore-band region (ignore_band.py): not background, but no bar to mining


def ignore_path_of(im_file: str | Path) -> Path:
    """The ignore sidecar of an image: the last ``/images/`` becomes ``/ignore/``, suffix ``.txt``."""
    s = str(im_file)
    a, b = f"{os.sep}images{os.sep}", f"{os.sep}ignore{os.sep}"
    return Path(b.join(s.rsplit(a, 1)) if a in s else s).with_suffix(".txt")


def band_path_of(im_file: str | Path) -> Path:
    """The ignore-band sidecar of an image: the last ``/images/`` becomes ``/ignore_band/``, suffix ``.txt``."""
    s = str(im_file)
    a, b = f"{os.sep}images{os.sep}", f"{os.sep}ignore_band{os.sep}"
    return Path(b.join(s.rsplit(a, 1)) if a in s else s).with_suffix(".txt")


def read_ignore_regions(path: Path) -> torch.Tensor:
    """(K, 4) normalised cx cy w h of a sidecar file; empty when there is none. Bad lines raise naming file:line."""
    path = Path(path)
    if not path.is_file():
        return torch.zeros(0, 4)
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            v = line.split()
            if len(v) != 4:
                raise ValueError(f"{path}:{n}: an ignore region is 'cx cy w h', got {line.strip()!r}")
            try:
                rows.append([float(x) for x in v])
            except ValueError as e:
                raise ValueError(f"{path}:{n}: non-numeric ignore region {line.strip()!r}") from e
    return torch.tensor(rows).view(-1, 4)


def split_ignore_rows(batch: dict) -> dict:
    """Move the region rows (class ``-1``, ignore regions, and ``-2``, the ignore band) of a collated batch into
    ``ignore_bboxes`` (K, 4), ``ignore_batch_idx`` (K,) and ``ignore_kind`` (K,) (their class).

    The remaining ``cls`` / ``bboxes`` / ``batch_idx`` keep their order (Ultralytics' collate sorts by image, and a
    boolean mask preserves it). A batch without such rows gets empty ``ignore_*`` tensors, so the keys always exist.

    Examples:
        >>> b = {"cls": torch.tensor([[0.0], [-1.0], [-2.0]]), "bboxes": torch.rand(3, 4),
        ...      "batch_idx": torch.tensor([0.0, 1.0, 1.0])}
        >>> b = split_ignore_rows(b)
        >>> b["cls"].shape[0], b["ignore_batch_idx"].tolist(), b["ignore_kind"].tolist()
        (1, [1.0, 1.0], [-1, -2])
    """
    cls = batch["cls"]
    first = cls[:, 0] if cls.ndim == 2 else cls.view(-1)
    region = first < 0
    batch["ignore_bboxes"] = batch["bboxes"][region]
    batch["ignore_batch_idx"] = batch["batch_idx"].view(-1)[region]
    batch["ignore_kind"] = first[region].round().long()
    if region.any():
        keep = ~region
        batch["cls"] = batch["cls"][keep]
        batch["bboxes"] = batch["bboxes"][keep]
        batch["batch_idx"] = batch["batch_idx"][keep]
    return batch


def points_in_regions(points: torch.Tensor, regions: torch.Tensor, region_image: torch.Tensor, n_images: int):
    """Which points of each image lie inside one of that image's regions.

    Args:
        points (torch.Tensor): (A, 2) x, y of the anchor (or grid cell) centres, in pixels.
        regions (torch.Tensor): (K, 4) xyxy regions in pixels (``regions_to_pixels``).
        region_image (torch.Tensor): (K,) image index of each region.
        n_images (int): B.

    Returns:
        (torch.Tensor): (B, A) bool.

    Examples:
        >>> pts = torch.tensor([[4.0, 4.0], [12.0, 4.0]])
        >>> points_in_regions(pts, torch.tensor([[0.0, 0.0, 8.0, 8.0]]), torch.tensor([1]), 2)
        tensor([[False, False],
                [ True, False]])
    """
    out = torch.zeros(n_images, points.shape[0], dtype=torch.bool, device=points.device)
    if not len(regions):
        return out
    x, y = points[None, :, 0], points[None, :, 1]
    r = regions.to(points.device, points.dtype)
    inside = (x >= r[:, None, 0]) & (x <= r[:, None, 2]) & (y >= r[:, None, 1]) & (y <= r[:, None, 3])  # (K, A)
    img = region_image.to(points.device).long()
    counts = torch.zeros(out.shape, dtype=torch.int32, device=out.device).index_add_(0, img, inside.int())
    return counts > 0


def regions_to_pixels(batch: dict, imgsz_hw) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's ignore regions as (K, 4) xyxy pixels of the network input, and their (K,) image index."""
    boxes = batch.get("ignore_bboxes")
    if boxes is None or not len(boxes):
        return torch.zeros(0, 4), torch.zeros(0, dtype=torch.long)
    h, w = float(imgsz_hw[0]), float(imgsz_hw[1])
    xyxy = xywh2xyxy(boxes.float()) * torch.tensor([w, h, w, h], device=boxes.device)
    return xyxy, batch["ignore_batch_idx"].view(-1).long()


class IgnoreRegionDataset(YOLODataset):
    """``YOLODataset`` whose training samples carry the image's ignore regions as class ``-1`` rows (module docstring).

    A sidecar with a bad line is skipped with one warning naming the file and line (its image still trains, without
    regions), and counted in ``bad_sidecars``; a missing sidecar means no regions. Images with polygon segments get
    no regions (their rows must pair with segments).
    """

    def __init__(self, *args, **kwargs):
        """Upstream set-up, then every image's sidecar is read once."""
        super().__init__(*args, **kwargs)
        self.load_regions()

    @classmethod
    def from_dataset(cls, ds, **attrs):
        """Turn a built ``YOLODataset`` into this class in place (the trainer builds datasets the upstream way, with
        its split fractions, caching and rect shapes, and only adds the regions). Other dataset classes (multi-modal,
        segmentation) are returned unchanged, with a warning if they have sidecars."""
        if type(ds) is YOLODataset:
            ds.__class__ = cls
            for k, v in attrs.items():  # settings a subclass reads while loading (e.g. soft_min_score)
                setattr(ds, k, v)
            ds.load_regions()
        elif any(ignore_path_of(lb["im_file"]).is_file() for lb in ds.labels[:100]):
            LOGGER.warning(f"ignore regions are used only with detection datasets, not {type(ds).__name__}")
        return ds

    @staticmethod
    def collate_fn(batch: list[dict]) -> dict:
        """Upstream collate after widening an empty image's (0, 1) ``cls`` (upstream ``Format``) to the batch's width
        (soft scores, box ids: more than one column)."""
        width = max(b["cls"].shape[1] for b in batch if b["cls"].ndim == 2)
        for b in batch:
            if b["cls"].shape[0] == 0 and b["cls"].shape[1] != width:
                b["cls"] = torch.zeros(0, width)
        return YOLODataset.collate_fn(batch)

    def load_regions(self) -> None:
        """Read the sidecars into ``regions`` and the ignore band's into ``band`` (im_file → (K, 4) normalised cx cy
        w h); bad ones skipped and counted in ``bad_sidecars``."""
        self.regions, self.band, self.bad_sidecars = {}, {}, 0
        for lb in self.labels:
            f = lb["im_file"]
            for store, path, what in ((self.regions, ignore_path_of(f), "ignore regions"),
                                      (self.band, band_path_of(f), "ignore band")):
                try:
                    r = read_ignore_regions(path).numpy().astype(np.float32)
                except ValueError as e:
                    self.bad_sidecars += 1
                    LOGGER.warning(f"{self.prefix}skipping {what}: {e}")
                    continue
                if len(r):
                    store[f] = np.clip(r, 0.0, 1.0)
        n = sum(len(r) for r in self.regions.values())
        if n:
            LOGGER.info(f"{self.prefix}{n} ignore regions in {len(self.regions)} images (not taught as background)")
        n = sum(len(r) for r in self.band.values())
        if n:
            LOGGER.info(f"{self.prefix}{n} ignore-band regions in {len(self.band)} images (the teacher's uncovered "
                        f"sub-threshold boxes: not taught as background)")

    def enable_box_ids(self) -> int:
        """Carry each label row's *box id* (its row in the train set's labels, in label order) as a last ``cls``
        column through the augmentations (``memory.py``; the trainer moves it to ``batch["box_id"]``); the ignore
        rows get −1 there. Returns the number of ids. The column is float32, exact below 2**24 ids."""
        starts, n = {}, 0
        for lb in self.labels:
            starts[lb["im_file"]] = n
            n += len(lb["cls"])
        if n >= 2**24:
            raise ValueError(f"{self.prefix}select_memory supports up to 2**24 train boxes, this dataset has {n}")
        self.box_id_start, self.n_box_ids = starts, n
        return n

    def update_labels_info(self, label: dict) -> dict:
        """Replace the image's labels by its refined ones (``refined``: im_file → ((n, 5) class + normalised cx cy w h,
        (n,) source row of each in the label file or −1 for an added box), set by the trainer's in-run refinement,
        ``refine_every``), then append the box ids (``enable_box_ids``; a refined box keeps its source's id, an added
        one gets −1), the image's pooled mined boxes (``mined_pool``: im_file → (q, 5) class + normalised cx cy w h,
        set by the trainer under ``mine_pool``; box id −1) and its regions as class ``-1`` rows before upstream builds
        its ``Instances``."""
        plain = not len(label.get("segments", [])) and label.get("keypoints") is None
        src = None
        ref = getattr(self, "refined", {}).get(label.get("im_file"))
        if ref is not None and plain:  # rows must pair with segments: images with polygons keep their labels
            rows, src = ref
            label["cls"] = rows[:, :1].astype(np.float32)
            label["bboxes"] = rows[:, 1:5].astype(np.float32)
        starts = getattr(self, "box_id_start", None)
        if starts is not None:
            c0 = label["cls"]
            cls = c0.reshape(-1, c0.shape[-1]) if c0.ndim == 2 else c0.reshape(-1, 1)
            start = starts.get(label.get("im_file"))  # None: an image the ids were not counted for (none expected)
            rows_of = np.arange(len(cls)) if src is None else np.asarray(src)
            ids = (np.full(len(cls), -1, np.float32) if start is None
                   else np.where(rows_of >= 0, start + rows_of, -1).astype(np.float32))
            label["cls"] = np.concatenate([cls, ids[:, None]], 1).astype(np.float32)
        pool = getattr(self, "mined_pool", {}).get(label.get("im_file"))  # (q, 5) class + cx cy w h (``mine_pool``)
        if pool is not None and len(pool) and plain:
            c0 = label["cls"]
            cls = c0.reshape(-1, c0.shape[-1]) if c0.ndim == 2 else c0.reshape(-1, 1)
            rows = np.full((len(pool), cls.shape[1]), -1, np.float32)  # a mined box has no box id (−1)
            rows[:, 0] = pool[:, 0]
            label["cls"] = np.concatenate([cls, rows]).astype(np.float32)
            label["bboxes"] = np.concatenate([label["bboxes"].reshape(-1, 4), pool[:, 1:5]]).astype(np.float32)
        for store, kind in ((self.regions, IGNORE_CLASS), (self.band, BAND_CLASS)):
            r = store.get(label.get("im_file"))
            if r is not None and len(r) and plain:
                c0 = label["cls"]
                cls = c0.reshape(-1, c0.shape[-1]) if c0.ndim == 2 else c0.reshape(-1, 1)
                width = cls.shape[1]  # 1, or 1 + C with soft scores (soft.py): every column of a region row is kind
                label["cls"] = np.concatenate([cls, np.full((len(r), width), kind, np.float32)]).astype(np.float32)
                label["bboxes"] = np.concatenate([label["bboxes"].reshape(-1, 4), r]).astype(np.float32)
        return super().update_labels_info(label)
