"""The Ultralytics adapter: per-positive-anchor loss terms and a loss that ignores dropped positives.

A *loss family* is the small interface the co-teaching criterion needs from a detection head:

- ``decode(preds) -> Decoded``: the model's raw predictions laid out per anchor;
- ``assign(decoded, batch) -> Assignment``: positives and their targets (from the model's own assigner);
- ``selection_terms(decoded, assignment, batch, signal) -> dict``: per-positive terms ``box``, ``cls``, ``dfl``
  (``obj`` for heads with objectness) of ``decoded``'s model evaluated at ``assignment``'s positives;
- ``masked_loss(decoded, assignment, keep, ignore, keep_cls) -> (loss, items)``: the training loss on kept positives
  only (``keep_cls``, when given, keeps the class/objectness terms separately from the box terms: ``drop_terms=split``).

``AnchorFreeLoss`` implements it for Ultralytics' anchor-free ``Detect`` head (YOLOv5u, v8, 11, 12). A head with
objectness (the paper's anchor-based YOLOv5) plugs in as a second family with ``has_objectness = True``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .ignore_regions import points_in_regions, regions_to_pixels
from .missing import unbiased_targets
from .mutual import bernoulli_kl, categorical_kl
from .compat import DFLoss, bbox2dist, bbox_iou, is_end2end_head, make_anchors, v8DetectionLoss


@dataclass
class Decoded:
    """One model's predictions per anchor (B images, A anchors)."""

    pred_distri: torch.Tensor  # (B, A, 4*reg_max) box distribution logits
    pred_scores: torch.Tensor  # (B, A, nc) class logits
    pred_bboxes: torch.Tensor  # (B, A, 4) decoded xyxy boxes in grid units
    anchor_points: torch.Tensor  # (A, 2) grid units
    stride_tensor: torch.Tensor  # (A, 1)
    imgsz: torch.Tensor  # (2,) h, w in pixels


@dataclass
class Assignment:
    """Positives of one model and their targets, from that model's task-aligned assigner."""

    fg: torch.Tensor  # (B, A) bool, positive anchors
    rows: torch.Tensor  # (B, A) long, row of batch['cls'] / batch['bboxes'] each positive is assigned to; -1 off fg
    target_bboxes: torch.Tensor  # (B, A, 4) xyxy pixels
    target_scores: torch.Tensor  # (B, A, nc) one-hot x normalised alignment (0 off fg)
    n_targets: int  # rows in the batch's targets
    region: torch.Tensor | None = None  # (B, A) bool, background anchors inside an ignore region (never background)

    @property
    def fg_rows(self) -> torch.Tensor:
        """(M,) target row of each positive, in ``fg`` order."""
        return self.rows[self.fg]

    @property
    def fg_images(self) -> torch.Tensor:
        """(M,) image index of each positive, in ``fg`` order."""
        return self.fg.nonzero()[:, 0]

    @property
    def n_images(self) -> int:
        """Images in the batch."""
        return self.fg.shape[0]

    def expand_images(self, drop: torch.Tensor) -> torch.Tensor:
        """(B,) bool of dropped images → the ``ignore`` mask ``masked_loss`` takes: (B, A), every anchor of them."""
        return drop[:, None].expand_as(self.fg)


def target_rows(batch_idx: torch.Tensor, target_gt_idx: torch.Tensor, fg: torch.Tensor) -> torch.Tensor:
    """Map the assigner's per-image GT slot to the row of the batch's flat target list.

    Args:
        batch_idx (torch.Tensor): (N,) image index of each target, sorted (Ultralytics' collate keeps it sorted).
        target_gt_idx (torch.Tensor): (B, A) slot within the image (meaningless off ``fg``).
        fg (torch.Tensor): (B, A) bool.

    Returns:
        (torch.Tensor): (B, A) long row index, -1 where not positive.
    """
    b = fg.shape[0]
    counts = torch.bincount(batch_idx.long().view(-1), minlength=b)[:b]
    offsets = torch.cat([counts.new_zeros(1), counts.cumsum(0)[:-1]])  # (B,) first row of each image
    rows = offsets[:, None] + target_gt_idx.long()
    return torch.where(fg, rows, torch.full_like(rows, -1))


class AnchorFreeLoss(v8DetectionLoss):
    """Loss family for Ultralytics' anchor-free ``Detect`` head (DFL boxes, task-aligned assigner, no objectness).

    With nothing dropped, ``masked_loss`` reproduces ``v8DetectionLoss`` exactly (``tests/test_loss.py``). The
    assignment and loss halves mirror ``v8DetectionLoss.get_assigned_targets_and_loss`` of ultralytics 8.4.190
    (utils/loss.py:423-490), split in two so that targets can be shared with the peer and positives masked.

    Args:
        model (DetectionModel): De-paralleled model with ``args`` (hyp) set.

    Examples:
        >>> loss_fn = AnchorFreeLoss(model)
        >>> d = loss_fn.decode(model(batch["img"]))
        >>> a = loss_fn.assign(d, batch)
        >>> loss, items = loss_fn.masked_loss(d, a)
    """

    family = "anchor-free"
    has_objectness = False
    miss_rate = 0.0  # the share of objects the labels are believed to miss (missing.py; set by the criterion)

    def __init__(self, model, tal_topk: int = 10):
        """Build from a detection model; heads with the end-to-end loss are refused (never trained wrongly)."""
        if is_end2end_head(model):
            raise NotImplementedError(
                "co-teaching does not support end-to-end heads (YOLO26, YOLOv10: one-to-one + one-to-many loss); "
                "use an anchor-free v5/v8/11 detection yaml such as yolov5n.yaml or yolov8n.yaml"
            )
        super().__init__(model, tal_topk=tal_topk)
        self.dfl = DFLoss(self.reg_max) if self.use_dfl else None

    def decode(self, preds) -> Decoded:
        """Lay out raw head outputs per anchor and decode boxes (grid units)."""
        preds = self.parse_output(preds)
        pred_distri = preds["boxes"].permute(0, 2, 1).contiguous()
        pred_scores = preds["scores"].permute(0, 2, 1).contiguous()
        anchor_points, stride_tensor = make_anchors(preds["feats"], self.stride, 0.5)
        imgsz = torch.tensor(preds["feats"][0].shape[2:], device=self.device, dtype=pred_scores.dtype) * self.stride[0]
        pred_bboxes = self.bbox_decode(anchor_points, pred_distri)  # xyxy, (b, h*w, 4)
        return Decoded(pred_distri, pred_scores, pred_bboxes, anchor_points, stride_tensor, imgsz)

    @torch.no_grad()
    def assign(self, d: Decoded, batch: dict) -> Assignment:
        """Run the task-aligned assigner on this model's own (detached) predictions."""
        batch_size = d.pred_scores.shape[0]
        targets = torch.cat((batch["batch_idx"].view(-1, 1), batch["cls"].view(-1, 1), batch["bboxes"]), 1)
        targets = self.preprocess(targets.to(self.device), batch_size, scale_tensor=d.imgsz[[1, 0, 1, 0]])
        gt_labels, gt_bboxes = targets.split((1, 4), 2)  # cls, xyxy
        mask_gt = gt_bboxes.sum(2, keepdim=True).gt_(0.0)
        _, target_bboxes, target_scores, fg, target_gt_idx = self.assigner(
            d.pred_scores.detach().sigmoid(),
            (d.pred_bboxes.detach() * d.stride_tensor).type(gt_bboxes.dtype),
            d.anchor_points * d.stride_tensor,
            gt_labels,
            gt_bboxes,
            mask_gt,
        )
        fg = fg.bool()
        rows = target_rows(batch["batch_idx"].to(self.device), target_gt_idx, fg)
        soft = batch.get("soft_scores")
        if soft is not None and len(soft):  # soft distillation: the teacher's scores replace the one-hot label
            align = target_scores.sum(-1, keepdim=True)  # one-hot x normalised alignment -> the alignment
            target_scores = align * soft.to(self.device, target_scores.dtype)[rows.clamp(min=0)] * fg[..., None]
        region = None
        boxes, images = regions_to_pixels(batch, d.imgsz)
        if len(boxes):
            region = points_in_regions(d.anchor_points * d.stride_tensor, boxes, images, batch_size) & ~fg
        return Assignment(fg, rows, target_bboxes, target_scores, int(batch["cls"].shape[0]), region)

    @torch.no_grad()
    def peer_boxes(self, d: Decoded, a: Assignment, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """``d``'s predicted boxes at ``a``'s positives, normalised xyxy (M, 4), and its probability of each positive's
        labelled class (M,): the peer's view of this model's objects (box correction, ``correction.py``)."""
        wh = d.imgsz[[1, 0, 1, 0]]
        boxes = (d.pred_bboxes.detach() * d.stride_tensor)[a.fg].float() / wh
        labels = batch["cls"].view(-1).to(self.device).long()[a.fg_rows]
        prob = d.pred_scores.detach()[a.fg].float().sigmoid().gather(1, labels[:, None]).view(-1)
        return boxes, prob

    @staticmethod
    def set_target_boxes(d: Decoded, a: Assignment, boxes: torch.Tensor, moved: torch.Tensor) -> Assignment:
        """Replace the regression target of every positive of a ``moved`` object by its new box (normalised xyxy)."""
        m = moved[a.fg_rows]
        if m.any():
            new = boxes[a.fg_rows].to(a.target_bboxes.dtype) * d.imgsz[[1, 0, 1, 0]].to(a.target_bboxes.dtype)
            tb = a.target_bboxes.clone()
            tb[a.fg] = torch.where(m[:, None], new, tb[a.fg])
            a.target_bboxes = tb
        return a

    @torch.no_grad()
    def peer_class_probs(self, d: Decoded, a: Assignment) -> torch.Tensor:
        """(M, C) ``d``'s class probabilities at ``a``'s positives (class correction)."""
        return d.pred_scores.detach()[a.fg].float().sigmoid()

    def peer_confidence(self, d: Decoded, a: Assignment) -> torch.Tensor:
        """(M,) ``d``'s confidence that an object of any class is at each of ``a``'s positives (its best class
        probability; ``extent_iou``)."""
        return self.peer_class_probs(d, a).amax(1)

    @staticmethod
    def set_class_targets(a: Assignment, targets: torch.Tensor, moved: torch.Tensor) -> Assignment:
        """Class targets of the positives of ``moved`` objects become ``alignment × targets[row]`` (soft)."""
        m = moved[a.fg_rows]
        if m.any():
            ts = a.target_scores.clone()
            cur = ts[a.fg]
            new = cur.sum(-1, keepdim=True) * targets[a.fg_rows].to(ts.dtype)
            ts[a.fg] = torch.where(m[:, None], new, cur)
            a.target_scores = ts
        return a

    @torch.no_grad()
    def detections(self, d: Decoded) -> torch.Tensor:
        """(B, A, 4 + nc) every anchor's box (normalised xyxy of the input) and class probabilities (box mining)."""
        boxes = (d.pred_bboxes.detach() * d.stride_tensor).float() / d.imgsz[[1, 0, 1, 0]]
        return torch.cat([boxes, d.pred_scores.detach().float().sigmoid()], -1)

    @torch.no_grad()
    def confidence(self, d: Decoded) -> torch.Tensor:
        """(B, A) the model's best class probability at every anchor (its detection confidence)."""
        return d.pred_scores.detach().sigmoid().amax(-1)

    @staticmethod
    def with_background_ignored(a: Assignment, masks: list[torch.Tensor]) -> Assignment:
        """``a`` with the background anchors of ``masks`` ((B, A) bool, one entry) added to its ignore regions."""
        extra = masks[0] & ~a.fg
        a.region = extra if a.region is None else a.region | extra
        return a

    @torch.no_grad()
    def selection_terms(self, d: Decoded, a: Assignment, batch: dict, signal: str = "hard") -> dict[str, torch.Tensor]:
        """Per-positive loss terms of the model that produced ``d``, at the positives and targets of ``a``.

        ``d`` may come from the peer: this is how the peer judges this model's positives (same anchor grid).

        Args:
            d (Decoded): Predictions of the judging model.
            a (Assignment): Positives and targets being judged.
            batch (dict): The batch (``cls`` gives each positive's hard label).
            signal (str): ``hard``: ``box = 1 − CIoU``, ``cls = mean_c BCE(logit, one_hot(label))`` (the paper's
                YOLOv5 definitions; BCE is mean-reduced over classes as in YOLOv5). ``weighted``: the terms of the
                Ultralytics loss, weighted by the assigner's soft target (ablation).

        Returns:
            (dict[str, torch.Tensor]): ``box``, ``cls``, ``dfl``, each (M,) float32 over ``a.fg`` in order.
        """
        if d.pred_scores.shape[:2] != a.fg.shape:
            raise ValueError(f"peer anchor grid {tuple(d.pred_scores.shape[:2])} != assignment {tuple(a.fg.shape)}")
        fg = a.fg
        stride = d.stride_tensor
        pb = d.pred_bboxes[fg].float()  # (M, 4) grid units
        tb = (a.target_bboxes / stride)[fg].float()
        box = 1.0 - bbox_iou(pb, tb, xywh=False, CIoU=True).view(-1)  # (M,)
        ps = d.pred_scores[fg].float()  # (M, nc)
        if self.use_dfl:
            ltrb = bbox2dist(d.anchor_points, a.target_bboxes / stride, self.reg_max - 1)[fg]
            dfl = self.dfl(d.pred_distri[fg].float().view(-1, self.reg_max), ltrb.float()).view(-1)
        else:
            dfl = (d.pred_bboxes[fg].float() - tb).abs().mean(-1)
        if signal == "hard":
            labels = batch["cls"].view(-1).to(self.device).long()[a.fg_rows]
            onehot = F.one_hot(labels, self.nc).float()
            cls = F.binary_cross_entropy_with_logits(ps, onehot, reduction="none").mean(-1)
        elif signal == "weighted":
            ts = a.target_scores[fg].float()
            w = ts.sum(-1)
            box, dfl = box * w, dfl * w
            cls = F.binary_cross_entropy_with_logits(ps, ts, reduction="none").sum(-1)
        else:
            raise ValueError(f"signal must be 'hard' or 'weighted', got {signal!r}")
        return {"box": box, "cls": cls, "dfl": dfl}

    def masked_loss(
        self,
        d: Decoded,
        a: Assignment,
        keep: torch.Tensor | None = None,
        ignore: torch.Tensor | None = None,
        keep_cls: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss (box, cls, dfl; gains applied, not multiplied by batch size) on kept positives only.

        A dropped positive is *ignored*: its box/DFL terms vanish and its classification row is removed from the
        BCE, so it is neither a positive nor taught as background. All three terms are normalised by the kept
        target-score mass (the upstream normaliser restricted to kept positives): the loss stays an average over
        the objects the model is trained on, as in co-teaching's mean over the selected samples; the background
        share of the BCE grows by the ratio of all to kept target mass, about 1 / (1 − r_e) (1.25 at r̂ = 0.2).

        Args:
            d (Decoded): This model's predictions (with gradient).
            a (Assignment): This model's assignment.
            keep (torch.Tensor, optional): (B, A) bool, positives to train on; None keeps all (= upstream loss).
            ignore (torch.Tensor, optional): (B, A) bool, anchors removed from the BCE entirely (dropped positives;
                every anchor of a dropped image in per-image mode). Defaults to ``fg & ~keep_cls``. Background anchors
                inside the batch's ignore regions (``a.region``) are always added.
            keep_cls (torch.Tensor, optional): (B, A) bool, positives whose classification is trained, when it is
                judged apart from the box (``drop_terms=split``): then ``keep`` governs only the box and DFL terms,
                each group normalised by its own kept target mass. Defaults to ``keep``.

        Returns:
            loss (torch.Tensor): (3,) box, cls, dfl.
            items (dict[str, torch.Tensor]): Detached terms keyed by ``loss_names``.
        """
        loss = torch.zeros(3, device=self.device)
        dtype = d.pred_scores.dtype
        ts = a.target_scores
        keep_cls = keep if keep_cls is None else keep_cls
        if keep is None and keep_cls is None:
            kept = a.fg
            tss = tss_cls = ts.sum().clamp_(min=1)
        else:
            kept = a.fg if keep is None else a.fg & keep
            kept_cls = a.fg if keep_cls is None else a.fg & keep_cls
            if ignore is None:
                ignore = a.fg & ~kept_cls
            tss = (ts * kept[..., None]).sum().clamp_(min=1)
            tss_cls = (ts * kept_cls[..., None]).sum().clamp_(min=1)
        if a.region is not None:  # background inside an ignore region: not taught as background
            ignore = a.region if ignore is None else ignore | a.region
        # missed objects (miss_rate): the positives' class targets divided by 1 - m, capped at 1 (missing.py)
        bce = self.bce(d.pred_scores, unbiased_targets(ts, self.miss_rate).to(dtype))  # (b, a, nc)
        if self.class_weights is not None:
            bce = bce * self.class_weights
        if ignore is not None:
            bce = bce * (~ignore)[..., None].to(bce.dtype)
        loss[1] = bce.sum() / tss_cls
        loss[0], loss[2] = self.bbox_loss(
            d.pred_distri,
            d.pred_bboxes,
            d.anchor_points,
            a.target_bboxes / d.stride_tensor,
            ts,
            tss,
            kept,
            d.imgsz,
            d.stride_tensor,
        )
        loss[0] *= self.hyp.box
        loss[1] *= self.hyp.cls
        loss[2] *= self.hyp.dfl
        return loss, dict(zip(self.loss_names, loss.detach()))

    def mutual_loss(self, d: Decoded, peer: Decoded, a: Assignment, where: str = "all") -> torch.Tensor:
        """(3,) box, cls, dfl terms pulling ``d`` toward its ``peer``'s detached predictions (``mutual.py``).

        cls: the Bernoulli KL of every anchor's class scores, summed like the BCE; dfl: the KL of the four edge
        distributions at this model's positives, weighted by their target score like the DFL term. Both are
        normalised by the target-score mass and carry the cls / dfl gains; the box term is 0 (the edges are the
        DFL term's). Zero where the two models agree. ``where="background"``: the class term only off this model's
        positives (where the label says nothing is there).
        """
        tss = a.target_scores.sum().clamp(min=1)
        loss = torch.zeros(3, device=self.device)
        kl = bernoulli_kl(d.pred_scores, peer.pred_scores)
        if where == "background":
            kl = kl * (~a.fg)[..., None].to(kl.dtype)
        loss[1] = kl.sum() / tss * self.hyp.cls
        if self.use_dfl and a.fg.any():
            w = a.target_scores.sum(-1)[a.fg]  # (M,)
            kl = categorical_kl(d.pred_distri[a.fg].view(-1, 4, self.reg_max),
                                peer.pred_distri[a.fg].view(-1, 4, self.reg_max)).mean(-1)
            loss[2] = (kl * w).sum() / tss * self.hyp.dfl
        return loss

    def __call__(self, preds, batch):
        """Upstream-compatible call: full loss x batch size and items, nothing dropped."""
        d = self.decode(preds)
        loss, items = self.masked_loss(d, self.assign(d, batch))
        return loss * d.pred_scores.shape[0], items


def build_loss_family(model):
    """Return the loss family for ``model``'s head, or raise a clear error for an unsupported head.

    A model class may name its own family with a ``coteach_loss_family`` attribute (a class taking the model);
    this is where a head with objectness plugs in. Plain ``DetectionModel``s get ``AnchorFreeLoss``.
    """
    family = getattr(model, "coteach_loss_family", None)
    if family is not None:
        return family(model)
    if type(model).__name__ != "DetectionModel":
        raise NotImplementedError(
            f"co-teaching supports detection models only, got {type(model).__name__}; use a detection yaml or .pt"
        )
    return AnchorFreeLoss(model)
