"""OWLv2 labeller: text prompts per class in, YOLO pseudo labels and scored auto labels out.

Pipeline per batch of images (../shared/notes/owlv2-transformers-5.md):

1. text embeddings of all prompts computed **once** (``get_text_features``), one query per prompt;
2. images decoded in DataLoader workers (``cv2``, which applies EXIF orientation as Ultralytics' loader does),
   preprocessed by the OWLv2 image processor **on the device** (pad bottom/right to a square with 0, anti-aliased
   resize to the model's size, CLIP normalisation);
3. vision tower + heads (``image_embedder``, ``class_predictor``, ``box_predictor``), optionally in fp16/bf16 on
   GPU, with ``torch.compile``, or with int8 dynamic quantisation of the linear layers (CPU fast mode);
4. per class the score is the sigmoid of the **max over its prompts** of the logits (``mean``: the logits averaged,
   as the OWL reference ensembles prompt templates); boxes (cxcywh normalised to the padded square) are scaled by
   ``max(h, w)`` exactly once and clipped to the image; with ``zoom`` TTA, boxes cut by an inner crop edge are dropped;
5. *auto labels*: boxes of at least 1 px (none squashed into the padding), TTA views fused by NMS, the top-K by best
   class score, with all per-class scores (soft labels);
   *pseudo labels*: per-class confidence thresholds on each class's own score (default 0.3), the best passing class,
   class-wise NMS, then one label per object across classes (``agnostic_iou``, default 0.7); written as YOLO txt
   normalised to the original image.

Auto-label format (``auto_labels/<split>/<stem>.npz``, read with ``numpy.load``): ``boxes`` (K, 4) float32
normalised ``cx cy w h`` of the original image; ``scores`` (K, C) float16 per-class scores (max over prompts);
``objectness`` (K,) float16; ``image_size`` (2,) int32 ``(w, h)``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from .noise import format_yolo_line, write_text_atomic
from .teachers import boxes_to_pixels, load_teacher

DEFAULT_MODEL = "google/owlv2-base-patch16-ensemble"
DEFAULT_TEMPLATE = "a photo of a {name}"  # prompt for a class that has none in the data yaml
IMG_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff", ".dng", ".mpo"}
TTA_MODES = ("flip", "zoom")


# ---------------------------------------------------------------- pure functions ---------------------------------
def class_prompts(names: dict[int, str], prompts: dict | None = None, template: str = DEFAULT_TEMPLATE):
    """Prompts per class: the data yaml's ``prompts:`` where given, ``template`` elsewhere.

    Args:
        names: Class index -> name.
        prompts: Class index -> prompt string or list of strings (the data yaml's ``prompts:`` key).
        template: Format string with ``{name}`` for classes without prompts.

    Returns:
        (dict[int, list[str]]): Non-empty prompt list per class.

    Examples:
        >>> class_prompts({0: "car", 1: "bus"}, {1: ["a bus", "a coach"]})
        {0: ['a photo of a car'], 1: ['a bus', 'a coach']}
    """
    prompts = {int(k): v for k, v in (prompts or {}).items()}
    bad = sorted(set(prompts) - set(names))
    if bad:
        raise ValueError(f"prompts: class ids {bad} are not in names (0..{len(names) - 1})")
    out = {}
    for c, name in sorted(names.items()):
        p = prompts.get(c) or [template.format(name=name.replace("_", " "))]
        p = [p] if isinstance(p, str) else list(p)
        if not all(isinstance(s, str) and s.strip() for s in p):
            raise ValueError(f"prompts: class {c} must map to non-empty strings, got {p!r}")
        out[c] = p
    return out


def aggregate_class_scores(logits: torch.Tensor, query_class: torch.Tensor, nc: int, how: str = "max") -> torch.Tensor:
    """Per-class logits from per-prompt logits (apply the sigmoid afterwards).

    Args:
        logits (torch.Tensor): (..., Q) class-predictor logits per prompt.
        query_class (torch.Tensor): (Q,) long, class of each prompt.
        nc (int): Number of classes.
        how (str): ``max`` (synonyms: a box is a car if any car prompt fires; the same as the max of the sigmoids) or
            ``mean`` (the OWL reference's prompt-template ensemble: logits averaged, then the sigmoid).

    Returns:
        (torch.Tensor): (..., nc) logits.

    Examples:
        >>> aggregate_class_scores(torch.tensor([[-2.0, 1.0, 0.5]]), torch.tensor([0, 0, 1]), 2, "mean")
        tensor([[-0.5000,  0.5000]])
    """
    out = logits.new_zeros(*logits.shape[:-1], nc)
    idx = query_class.to(logits.device).expand_as(logits)
    if how in ("max", "mean"):
        return out.scatter_reduce(-1, idx, logits, reduce="amax" if how == "max" else "mean", include_self=False)
    raise ValueError(f"aggregate must be 'max' or 'mean', got {how!r}")


def select_pseudo(boxes: torch.Tensor, class_scores: torch.Tensor, conf: torch.Tensor, iou: float,
                  fuse: str = "nms", min_size: float = 1.0, agnostic_iou: float | None = 0.7):
    """Hard pseudo labels from scored boxes: per-class thresholds, best passing class, NMS per class, then one label
    per object across classes.

    Each class's own score is compared with that class's threshold first, and a box takes the best class among those
    that pass (a box with car 0.35 against 0.5 and cyclist 0.25 against 0.2 is a cyclist). After class-wise NMS (or
    WBF), boxes of *different* classes overlapping by more than ``agnostic_iou`` are one object labelled twice (car
    0.60 and van 0.58 on the same car): only the higher-scoring one is kept. ``agnostic_iou=None`` turns that off.

    Args:
        boxes (torch.Tensor): (N, 4) pixel xyxy.
        class_scores (torch.Tensor): (N, C).
        conf (torch.Tensor): (C,) per-class confidence thresholds.
        iou (float): IoU of NMS / fusion within a class.
        fuse (str): ``nms`` or ``wbf`` (weighted box fusion: overlapping same-class boxes averaged by score).
        min_size (float): Boxes narrower or shorter than this (pixels) are dropped.
        agnostic_iou (float, optional): Cross-class duplicate suppression IoU.

    Returns:
        (tuple): boxes (M, 4), scores (M,), classes (M,) long, sorted by score.
    """
    import torchvision

    boxes, class_scores = boxes.float(), class_scores.float()
    passing = class_scores >= conf.to(class_scores.device)[None]
    score, cls = torch.where(passing, class_scores, torch.full_like(class_scores, -1.0)).max(-1)
    keep = passing.any(-1) & ((boxes[:, 2] - boxes[:, 0]) >= min_size) & ((boxes[:, 3] - boxes[:, 1]) >= min_size)
    boxes, score, cls = boxes[keep], score[keep], cls[keep]
    if fuse == "wbf":
        boxes, score, cls = weighted_box_fusion(boxes, score, cls, iou)
    elif fuse == "nms":
        k = torchvision.ops.batched_nms(boxes, score, cls, iou)
        boxes, score, cls = boxes[k], score[k], cls[k]
    else:
        raise ValueError(f"fuse must be 'nms' or 'wbf', got {fuse!r}")
    if agnostic_iou is not None and len(boxes):
        k = torchvision.ops.nms(boxes, score, agnostic_iou)
        boxes, score, cls = boxes[k], score[k], cls[k]
    order = score.argsort(descending=True)
    return boxes[order], score[order], cls[order]


def auto_candidates(boxes: torch.Tensor, class_scores: torch.Tensor, topk: int, min_size: float = 1.0,
                    fuse_iou: float | None = None) -> torch.Tensor:
    """Indices of the auto labels kept for an image: sized boxes only, views fused, the top-K by best class score.

    Args:
        boxes (torch.Tensor): (N, 4) pixel xyxy (all views, mapped back).
        class_scores (torch.Tensor): (N, C).
        topk (int): Auto labels kept.
        min_size (float): Boxes narrower or shorter than this (pixels) are dropped (e.g. clipped to zero height in the
            padding below a wide image).
        fuse_iou (float, optional): With several TTA views, near-duplicates across views are merged by class-agnostic
            NMS at this IoU (the best-scoring box keeps its score vector) before the top-K is taken.

    Returns:
        (torch.Tensor): (K,) long indices, by descending best score.
    """
    import torchvision

    best = class_scores.float().max(-1).values
    ok = (((boxes[:, 2] - boxes[:, 0]) >= min_size) & ((boxes[:, 3] - boxes[:, 1]) >= min_size)).nonzero().view(-1)
    if fuse_iou is not None and len(ok):
        ok = ok[torchvision.ops.nms(boxes[ok].float(), best[ok], fuse_iou)]
    return ok[best[ok].argsort(descending=True)][:topk]


def weighted_box_fusion(boxes: torch.Tensor, score: torch.Tensor, cls: torch.Tensor, iou: float):
    """Weighted box fusion (Solovyev et al. 2021), greedy: clusters of same-class boxes with IoU > ``iou`` to the
    cluster's best box are replaced by their score-weighted mean box with the cluster's mean score.

    Examples:
        >>> b = torch.tensor([[0., 0., 10., 10.], [1., 1., 11., 11.], [50., 50., 60., 60.]])
        >>> weighted_box_fusion(b, torch.tensor([0.9, 0.3, 0.5]), torch.tensor([0, 0, 0]), 0.5)[0]
        tensor([[ 0.2500,  0.2500, 10.2500, 10.2500],
                [50.0000, 50.0000, 60.0000, 60.0000]])
    """
    import torchvision

    out_b, out_s, out_c = [], [], []
    order = score.argsort(descending=True)
    boxes, score, cls = boxes[order], score[order], cls[order]
    used = torch.zeros(len(boxes), dtype=torch.bool)
    ious = torchvision.ops.box_iou(boxes, boxes) if len(boxes) else torch.zeros(0, 0)
    for i in range(len(boxes)):
        if used[i]:
            continue
        members = (~used) & (cls == cls[i]) & (ious[i] > iou)
        members[i] = True
        used |= members
        w = score[members]
        out_b.append((boxes[members] * w[:, None]).sum(0) / w.sum())
        out_s.append(w.mean())
        out_c.append(cls[i])
    if not out_b:
        return boxes[:0], score[:0], cls[:0]
    return torch.stack(out_b), torch.stack(out_s), torch.stack(out_c)


def to_yolo_lines(boxes: torch.Tensor, classes: torch.Tensor, w: int, h: int) -> str:
    """YOLO txt (``class cx cy w h`` normalised to the original image) for pixel xyxy boxes."""
    lines = []
    for (x1, y1, x2, y2), c in zip(boxes.tolist(), classes.tolist()):
        lines.append(format_yolo_line(c, (x1 + x2) / 2 / w, (y1 + y2) / 2 / h, (x2 - x1) / w, (y2 - y1) / h) + "\n")
    return "".join(lines)


def tta_views(img: np.ndarray, modes: tuple[str, ...]) -> list[tuple[np.ndarray, tuple]]:
    """Views of one image for test-time augmentation (data distillation) and how to map boxes back.

    ``identity`` always comes first; ``flip`` is the horizontally flipped original; ``zoom`` is ``ceil(long/short)``
    evenly spaced square crops along the long side, each of which OWLv2 sees at full resolution (a 16:9 frame wastes
    ~44 % of the padded square, a KITTI frame ~70 %).

    Returns:
        (list): ``(view, (flip, x0, y0))``: a view box maps back as ``x -> x + x0`` (after un-flipping in the view).
    """
    h, w = img.shape[:2]
    views = [(img, (False, 0, 0))]
    for m in modes:
        if m == "flip":
            views.append((np.ascontiguousarray(img[:, ::-1]), (True, 0, 0)))
        elif m == "zoom":
            s, long = min(h, w), max(h, w)
            n = math.ceil(long / s)
            if n < 2:
                continue
            for k in range(n):
                off = round(k * (long - s) / (n - 1))
                if w >= h:
                    views.append((img[:, off:off + s], (False, off, 0)))
                else:
                    views.append((img[off:off + s], (False, 0, off)))
        else:
            raise ValueError(f"unknown tta mode {m!r}; choose from {TTA_MODES}")
    return views


def map_back(boxes: torch.Tensor, view_w: int, how: tuple) -> torch.Tensor:
    """Map pixel xyxy boxes of a view (see ``tta_views``) to the original image."""
    flip, x0, y0 = how
    b = boxes.clone()
    if flip:
        b[:, 0], b[:, 2] = view_w - boxes[:, 2], view_w - boxes[:, 0]
    b[:, [0, 2]] += x0
    b[:, [1, 3]] += y0
    return b


def off_crop_edge(boxes: torch.Tensor, view_w: int, view_h: int, how: tuple, w: int, h: int, tol: float = 1.0):
    """Bool mask of a view's boxes (view pixels) that do *not* touch an inner crop edge.

    A zoom crop cuts objects at its edges inside the image; a box ending on such an edge is a piece of an object
    whose full box comes from the neighbouring crop or the full view, so it is dropped. Edges on the image border
    are not inner edges.

    Examples:
        >>> b = torch.tensor([[10.0, 5.0, 100.0, 40.0], [20.0, 5.0, 60.0, 40.0]])  # the first ends on x = 100
        >>> off_crop_edge(b, 100, 100, (False, 50, 0), 300, 100)  # crop x 50..150 of a 300-wide image
        tensor([False,  True])
    """
    flip, x0, y0 = how
    if flip or (x0 == 0 and y0 == 0 and view_w == w and view_h == h):
        return torch.ones(len(boxes), dtype=torch.bool)
    bad = torch.zeros(len(boxes), dtype=torch.bool)
    if x0 > 0:
        bad |= boxes[:, 0] <= tol
    if x0 + view_w < w:
        bad |= boxes[:, 2] >= view_w - tol
    if y0 > 0:
        bad |= boxes[:, 1] <= tol
    if y0 + view_h < h:
        bad |= boxes[:, 3] >= view_h - tol
    return ~bad


def cpu_has_bf16(cpuinfo: str | None = None) -> bool:
    """True when the CPU computes bf16 natively (``avx512_bf16`` or ``amx_bf16`` in its flags, Linux /proc/cpuinfo).

    Examples:
        >>> cpu_has_bf16("flags : fpu avx2 avx512f")
        False
    """
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:  # not Linux: let torch's oneDNN check answer
            try:
                return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
            except Exception:  # noqa: BLE001 - unknown: do not refuse
                return True
    flags = set(cpuinfo.replace(":", " ").split())
    return bool(flags & {"avx512_bf16", "amx_bf16"})


def image_patch_grid(sizes: list[tuple[int, int]], side: int, patch: int) -> tuple[int, int]:
    """Patch rows and columns that hold image (not padding) for a batch, in OWLv2's padded square of ``side`` pixels.

    Each (h, w) image sits top-left in a square of side ``max(h, w)`` resized to ``side``; it covers
    ``ceil(h·side/max / patch)`` patch rows (likewise columns). The batch takes the largest.

    Examples:
        >>> image_patch_grid([(375, 1242)], 960, 16)  # a KITTI frame: 19 of 60 rows hold image
        (19, 60)
    """
    rows = cols = 1
    for h, w in sizes:
        s = side / max(h, w)
        rows, cols = max(rows, math.ceil(h * s / patch - 1e-6)), max(cols, math.ceil(w * s / patch - 1e-6))
    g = side // patch
    return min(rows, g), min(cols, g)


def image_features_cropped(model, pixel_values: torch.Tensor, rows: int, cols: int):
    """OWLv2's image features and boxes computed on the top-left ``rows`` × ``cols`` patches only (``--skip-padding``).

    Mirrors transformers 5.x ``Owlv2VisionTransformer.forward``, ``Owlv2ForObjectDetection.image_embedder`` and
    ``box_predictor`` with the position-embedding grid and the box bias *cropped* (not interpolated: each kept patch
    keeps its own position), so boxes stay normalised to the padded square. Identical to the full path when nothing
    is cropped (square images); otherwise approximate, as the kept tokens no longer attend to padding tokens.

    Returns:
        feats (torch.Tensor): (B, rows·cols, D) image features.
        boxes (torch.Tensor): (B, rows·cols, 4) cxcywh normalised to the padded square.
    """
    vm = model.owlv2.vision_model
    emb = vm.embeddings
    p = emb.patch_size
    g = int(round((emb.position_embedding.weight.shape[0] - 1) ** 0.5))
    x = emb.patch_embedding(pixel_values[:, :, : rows * p, : cols * p].to(emb.patch_embedding.weight.dtype))
    x = x.flatten(2).transpose(1, 2)  # (B, rows*cols, D)
    pos = emb.position_embedding.weight
    d = pos.shape[-1]
    x = x + pos[1:].view(g, g, d)[:rows, :cols].reshape(1, -1, d)
    cls = (emb.class_embedding + pos[0]).expand(x.shape[0], 1, d)
    x = vm.pre_layernorm(torch.cat([cls, x], 1))
    x = vm.post_layernorm(vm.encoder(inputs_embeds=x).last_hidden_state)
    feats = model.layer_norm(x[:, 1:] * x[:, :1])  # image tokens merged with the class token
    bias = model.box_bias.view(g, g, 4)[:rows, :cols].reshape(-1, 4).to(feats.device)
    boxes = torch.sigmoid(model.box_head(feats) + bias)
    return feats, boxes


# ---------------------------------------------------------------- the model ---------------------------------------
@dataclass
class LabellerConfig:
    """Settings that determine the labels (all recorded in the manifest)."""

    model: str = DEFAULT_MODEL  # local checkpoint directory or hub id
    prompts: dict = field(default_factory=dict)  # class -> list of prompts (resolved)
    conf: list = field(default_factory=lambda: [0.3])  # per-class thresholds (one value = all classes)
    iou: float = 0.5  # NMS / fusion IoU
    topk: int = 300  # auto labels kept per image
    aggregate: str = "max"  # prompt aggregation per class: max | mean
    tta: tuple = ()  # flip, zoom
    fuse: str = "nms"  # nms | wbf, for TTA views and duplicates
    skip_padding: bool = False  # vision tower on the image's patch rows/columns only (exact for square images)
    agnostic_iou: float | None = 0.7  # one label per object: cross-class duplicates above this IoU suppressed (None: off)
    quantize: str = "none"  # none | int8 (dynamic, linear layers; CPU fast mode)
    dtype: str = "auto"  # auto (fp16 on CUDA, fp32 else) | fp32 | fp16 | bf16

    def key(self) -> dict:
        """What makes two label sets comparable; stored in and checked against the manifest."""
        d = asdict(self)
        d["tta"] = list(d["tta"])
        d["prompts"] = {str(k): v for k, v in d["prompts"].items()}
        return d


class OwlLabeller:
    """A teacher (OWLv2, OWL-ViT v1 or Grounding DINO: ``teachers.py``) with prompts, thresholds, TTA and fusion.

    Args:
        cfg (LabellerConfig): Model, prompts and thresholds.
        names (dict[int, str]): Class names (index order of the dataset).
        device (str): ``cpu``, ``cuda``, ``cuda:1``...
        compile (bool): ``torch.compile`` the vision tower (fixed batch shapes avoid recompiles).

    Examples:
        >>> lab = OwlLabeller(LabellerConfig(model="path/to/owlv2", prompts=class_prompts(names)), names)
        >>> results = lab.label([rgb_image])  # [(pseudo_boxes, scores, classes, auto_dict)]
    """

    def __init__(self, cfg: LabellerConfig, names: dict[int, str], device: str = "cpu", compile: bool = False):
        """Load the teacher (``from_pretrained``; the family from its config) and encode the prompts once."""
        self.cfg, self.names, self.nc = cfg, names, len(names)
        self.device = torch.device(device)
        dtype = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}.get(cfg.dtype)
        if dtype is None:
            dtype = torch.float16 if self.device.type == "cuda" else torch.float32
        if dtype != torch.float32 and self.device.type == "cpu" and dtype == torch.float16:
            raise ValueError("fp16 is not supported on CPU; use fp32 or bf16")
        if dtype == torch.bfloat16 and self.device.type == "cpu" and not cpu_has_bf16():
            raise ValueError("--dtype bf16 refused: this CPU has no bf16 units (no avx512_bf16 / amx_bf16 flag), so "
                             "bf16 would be emulated, about 10x slower than fp32; use --dtype fp32")
        if cfg.quantize not in ("none", "int8"):
            raise ValueError(f"quantize must be 'none' or 'int8', got {cfg.quantize!r}")
        if cfg.quantize == "int8" and self.device.type != "cpu":
            raise ValueError("int8 dynamic quantisation runs on CPU only")
        self.dtype = dtype
        conf = list(cfg.conf)
        if len(conf) == 1:
            conf = conf * self.nc
        if len(conf) != self.nc:
            raise ValueError(f"--conf takes 1 or nc={self.nc} values, got {len(conf)}")
        self.conf = torch.tensor(conf, dtype=torch.float32)
        self.teacher = load_teacher(cfg.model, self.device, dtype, cfg.quantize, compile)
        texts, qc = [], []
        for c, ps in sorted(cfg.prompts.items()):
            texts += ps
            qc += [int(c)] * len(ps)
        self.teacher.encode_prompts(texts)
        self.query_class = torch.tensor(qc, dtype=torch.long)

    @property
    def model(self):
        """The teacher's transformers model."""
        return self.teacher.model

    @torch.no_grad()
    def predict_raw(self, images: list[np.ndarray]):
        """Scored boxes for a batch of RGB uint8 images (any sizes).

        Returns:
            (list): Per image ``(boxes (P, 4) pixel xyxy float32, class_scores (P, C) float32, objectness (P,))``.
        """
        raw = self.teacher.predict(images, self.cfg.skip_padding)
        return [(b, aggregate_class_scores(lg, self.query_class, self.nc, self.cfg.aggregate).sigmoid(), ob)
                for b, lg, ob in raw]

    def label(self, images: list[np.ndarray], batch_size: int = 8):
        """Pseudo and auto labels for a list of RGB images (TTA views are batched together).

        Returns:
            (list): Per image ``dict(boxes, scores, classes, auto)`` with pixel boxes and the auto-label arrays.
        """
        jobs = []  # (image index, view, mapping)
        for i, im in enumerate(images):
            jobs += [(i, v, how) for v, how in tta_views(im, tuple(self.cfg.tta))]
        raw = []
        for s in range(0, len(jobs), batch_size):
            raw += self.predict_raw([j[1] for j in jobs[s:s + batch_size]])
        per_image = [[] for _ in images]
        for (i, view, how), (b, sc, ob) in zip(jobs, raw):
            h, w = images[i].shape[:2]
            k = off_crop_edge(b, view.shape[1], view.shape[0], how, w, h)  # pieces cut by a zoom crop: dropped
            per_image[i].append((map_back(b[k], view.shape[1], how), sc[k], ob[k]))
        results = []
        for im, parts in zip(images, per_image):
            h, w = im.shape[:2]
            b = torch.cat([p[0] for p in parts])
            sc = torch.cat([p[1] for p in parts])
            ob = torch.cat([p[2] for p in parts])
            pb, ps, pc = select_pseudo(b, sc, self.conf, self.cfg.iou, self.cfg.fuse, agnostic_iou=self.cfg.agnostic_iou)
            top = auto_candidates(b, sc, self.cfg.topk, fuse_iou=self.cfg.iou if len(parts) > 1 else None)
            tb = b[top]
            auto = {
                "boxes": np.stack([(tb[:, 0] + tb[:, 2]) / 2 / w, (tb[:, 1] + tb[:, 3]) / 2 / h,
                                   (tb[:, 2] - tb[:, 0]) / w, (tb[:, 3] - tb[:, 1]) / h], 1).astype(np.float32)
                if len(tb) else np.zeros((0, 4), np.float32),
                "scores": sc[top].numpy().astype(np.float16),
                "objectness": ob[top].numpy().astype(np.float16),
                "image_size": np.array([w, h], np.int32),
            }
            results.append({"boxes": pb, "scores": ps, "classes": pc, "auto": auto})
        return results


def settings_hash(key: dict) -> str:
    """Short stable hash of the label settings."""
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]


def save_npz_atomic(path: Path, **arrays) -> None:
    """``np.savez_compressed`` through a temporary file and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


__all__ = ["LabellerConfig", "OwlLabeller", "class_prompts", "aggregate_class_scores", "auto_candidates",
           "boxes_to_pixels", "off_crop_edge", "select_pseudo", "weighted_box_fusion", "tta_views", "map_back",
           "to_yolo_lines"]
