"""YOLOv5's ``ComputeLoss`` for the anchor-based head, on Ultralytics training batches.

Ported from ultralytics/yolov5 (AGPL-3.0) at commit 5081342f04fb287fc2e5f2b5a4e06752b7937b1c, ``utils/loss.py``
(``ComputeLoss.__init__``, ``__call__``, ``build_targets``; the focal-loss and autobalance options are not ported).
Differences from upstream:

- targets come from an Ultralytics batch (``batch_idx``, ``cls``, ``bboxes`` normalised xywh) instead of an (N, 6)
  tensor, and ``build_targets`` also returns the batch row of each positive (``Positives.rows``) so co-teaching can
  select whole objects;
- the gains are scaled as upstream's ``train.py`` does before its loss reads them: ``box × 3/nl``,
  ``cls × nc/80 · 3/nl``, ``obj × (imgsz/640)² · 3/nl`` (``scaled_gains``);
- the loss vector is ``(box, obj, cls)`` × batch size, returned with its detached items keyed by ``loss_names``, as
  Ultralytics' losses.

With the same predictions and targets it equals upstream's loss exactly (``tests/test_anchor.py`` against a vendored
copy of upstream's class).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..compat import bbox_iou
from ..ignore_regions import points_in_regions, regions_to_pixels
from ..missing import unbiased_targets
from ..mutual import bernoulli_kl

UPSTREAM_HYP = {"obj": 0.7, "anchor_t": 4.0, "obj_pw": 1.0, "cls_pw": 1.0}  # hyp.scratch-high values not in Ultralytics
BALANCE = {3: [4.0, 1.0, 0.4]}  # objectness weight per level (P3-P5); upstream's default for other level counts below
NEIGHBOUR_OFFSETS = torch.tensor([[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1]], dtype=torch.float32) * 0.5  # j,k,l,m


def scaled_gains(box: float, cls: float, obj: float, nc: int, nl: int, imgsz: int) -> tuple[float, float, float]:
    """Upstream ``train.py``'s scaling of the hyp gains to the number of classes, levels and image size.

    Examples:
        >>> scaled_gains(0.05, 0.3, 0.7, nc=7, nl=3, imgsz=640)  # the paper's gains on KITTI
        (0.05, 0.02625, 0.7)
    """
    return box * 3 / nl, cls * nc / 80 * 3 / nl, obj * (imgsz / 640) ** 2 * 3 / nl


@dataclass
class Positives:
    """YOLOv5's positives: per level, one entry per (target, matching anchor, cell), neighbour cells included."""

    tcls: list[torch.Tensor]  # per level (n_i,) class
    tbox: list[torch.Tensor]  # per level (n_i, 4) xywh in grid units, xy relative to the cell
    indices: list[tuple[torch.Tensor, ...]]  # per level (image, anchor, gj, gi), each (n_i,)
    anchors: list[torch.Tensor]  # per level (n_i, 2) anchor wh in grid units
    rows: list[torch.Tensor]  # per level (n_i,) row of the batch's targets


class ComputeLoss:
    """YOLOv5's loss: 1 − CIoU box loss, objectness BCE against the detached IoU, class BCE (skipped for nc = 1).

    Args:
        model (AnchorDetectionModel): De-paralleled model; ``model.args`` gives ``box``, ``cls`` and ``imgsz``,
            ``model.anchor_hyp`` (optional) ``obj``, ``anchor_t``, ``obj_pw``, ``cls_pw`` (defaults ``UPSTREAM_HYP``).
    """

    loss_names = ("box_loss", "obj_loss", "cls_loss")

    def __init__(self, model):
        """Read the head and the gains (scaled as upstream's train.py)."""
        device = next(model.parameters()).device
        m = model.model[-1]
        h = {**UPSTREAM_HYP, **(getattr(model, "anchor_hyp", None) or {})}
        args = model.args
        get = (lambda k, d=None: getattr(args, k, d)) if not isinstance(args, dict) else args.get
        self.box_gain, self.cls_gain, self.obj_gain = scaled_gains(
            float(get("box", 0.05)), float(get("cls", 0.3)), float(h["obj"]), m.nc, m.nl, int(get("imgsz", 640))
        )
        self.anchor_t = float(h["anchor_t"])
        self.BCEcls = nn.BCEWithLogitsLoss(pos_weight=torch.tensor([h["cls_pw"]], device=device))
        self.BCEobj = nn.BCEWithLogitsLoss(pos_weight=torch.tensor([h["obj_pw"]], device=device))
        self.balance = BALANCE.get(m.nl, [4.0, 1.0, 0.25, 0.06, 0.02])
        self.gr = 1.0  # objectness target = detached IoU
        self.na, self.nc, self.nl = m.na, m.nc, m.nl
        self.anchors = m.anchor_wh
        self.device = device
        self.drop_obj = h.get("drop_obj", "ignore")  # co-teaching only (AnchorLoss.masked_loss)

    @staticmethod
    def targets_from_batch(batch: dict, device) -> torch.Tensor:
        """(N, 7) ``[image, class, x, y, w, h, row]`` from an Ultralytics batch (upstream's targets plus the row)."""
        n = batch["cls"].shape[0]
        return torch.cat(
            (
                batch["batch_idx"].view(-1, 1).float(),
                batch["cls"].view(-1, 1).float(),
                batch["bboxes"].view(-1, 4).float(),
                torch.arange(n, dtype=torch.float32).view(-1, 1).to(batch["cls"].device),
            ),
            1,
        ).to(device)

    def build_targets(self, p: list[torch.Tensor], targets: torch.Tensor) -> Positives:
        """Upstream ``build_targets``: anchors whose wh ratio to a target is below ``anchor_t``, in the target's cell
        and the two nearest neighbouring cells (x and y), on every level.

        Args:
            p (list[torch.Tensor]): Per level (B, na, ny, nx, no).
            targets (torch.Tensor): (N, 7) from ``targets_from_batch``.
        """
        na, nt = self.na, targets.shape[0]
        tcls, tbox, indices, anch, rows = [], [], [], [], []
        gain = torch.ones(8, device=self.device)  # normalised -> grid gain; the row column stays unscaled
        ai = torch.arange(na, device=self.device).float().view(na, 1).repeat(1, nt)
        targets = torch.cat((targets.repeat(na, 1, 1), ai[..., None]), 2)  # (na, nt, 8): ..., row, anchor
        g = 0.5
        off = NEIGHBOUR_OFFSETS.to(self.device)
        for i in range(self.nl):
            anchors, shape = self.anchors[i], p[i].shape
            gain[2:6] = torch.tensor(shape, device=self.device)[[3, 2, 3, 2]].float()
            t = targets * gain
            if nt:
                r = t[..., 4:6] / anchors[:, None]  # wh ratio
                j = torch.max(r, 1 / r).max(2)[0] < self.anchor_t
                t = t[j]
                gxy = t[:, 2:4]
                gxi = gain[[2, 3]] - gxy
                j, k = ((gxy % 1 < g) & (gxy > 1)).T
                left, right = ((gxi % 1 < g) & (gxi > 1)).T
                j = torch.stack((torch.ones_like(j), j, k, left, right))
                t = t.repeat((5, 1, 1))[j]
                offsets = (torch.zeros_like(gxy)[None] + off[:, None])[j]
            else:
                t = targets[0]
                offsets = 0
            bc, gxy, gwh, row, a = t.split((2, 2, 2, 1, 1), 1)
            a, (b, c) = a.long().view(-1), bc.long().T
            gij = (gxy - offsets).long()
            gi, gj = gij.T
            indices.append((b, a, gj.clamp_(0, shape[2] - 1), gi.clamp_(0, shape[3] - 1)))
            tbox.append(torch.cat((gxy - gij, gwh), 1))
            anch.append(anchors[a])
            tcls.append(c)
            rows.append(row.long().view(-1))
        return Positives(tcls, tbox, indices, anch, rows)

    @staticmethod
    def pred_iou(ps: torch.Tensor, anchors: torch.Tensor, tbox: torch.Tensor) -> torch.Tensor:
        """CIoU of the decoded boxes of positives ``ps`` (n, 5 + nc) with their targets (upstream's box decoding)."""
        pxy = ps[:, :2].sigmoid() * 2 - 0.5
        pwh = (ps[:, 2:4].sigmoid() * 2) ** 2 * anchors
        return bbox_iou(torch.cat((pxy, pwh), 1), tbox, CIoU=True).squeeze(-1)

    @staticmethod
    def raw_preds(preds):
        """The per-level raw tensors, from training output (a list) or inference output ``(y, raw)``."""
        return preds[1] if isinstance(preds, tuple) else preds

    def __call__(self, preds, batch: dict):
        """Loss ``(box, obj, cls) × batch size`` and its detached items, as upstream ``ComputeLoss.__call__``."""
        p = self.raw_preds(preds)
        lcls = torch.zeros(1, device=self.device)
        lbox = torch.zeros(1, device=self.device)
        lobj = torch.zeros(1, device=self.device)
        pos = self.build_targets(p, self.targets_from_batch(batch, self.device))
        for i, pi in enumerate(p):
            b, a, gj, gi = pos.indices[i]
            tobj = torch.zeros(pi.shape[:4], dtype=pi.dtype, device=self.device)
            if n := b.shape[0]:
                ps = pi[b, a, gj, gi]
                pcls = ps[:, 5:]
                iou = self.pred_iou(ps, pos.anchors[i], pos.tbox[i])
                lbox += (1.0 - iou).mean()
                iou = iou.detach().clamp(0).type(tobj.dtype)
                if self.gr < 1:
                    iou = (1.0 - self.gr) + self.gr * iou
                tobj[b, a, gj, gi] = iou
                if self.nc > 1:
                    t = torch.zeros_like(pcls)
                    t[range(n), pos.tcls[i]] = 1.0
                    lcls += self.BCEcls(pcls, t)
            lobj += self.BCEobj(pi[..., 4], tobj) * self.balance[i]
        lbox *= self.box_gain
        lobj *= self.obj_gain
        lcls *= self.cls_gain
        bs = p[0].shape[0]
        loss = torch.cat((lbox, lobj, lcls))
        return loss * bs, dict(zip(self.loss_names, loss.detach()))


@dataclass
class AnchorAssignment:
    """The positives of the anchor head as one flat list (levels concatenated), for the co-teaching criterion.

    Positives depend only on the targets and the anchors, so f and g (same anchors) get the same list and each model is
    judged by its peer at exactly its own positives (the paper's Algorithm 1).
    """

    pos: Positives
    fg: torch.Tensor  # (M,) all True: every entry is a positive
    fg_rows: torch.Tensor  # (M,) batch row of each positive
    fg_images: torch.Tensor  # (M,) image of each positive
    n_targets: int
    n_images: int
    regions: list | None = None  # per level (B, 1, ny, nx) bool: cells centred in an ignore region (never background)
    soft: torch.Tensor | None = None  # (N, nc) soft class targets per target row (soft distillation, class correction)
    soft_obj: bool = False  # soft distillation: objectness targets scaled by the teacher's best score too

    def expand_images(self, drop: torch.Tensor) -> torch.Tensor:
        """Dropped images stay a (B,) mask: ``masked_loss`` removes their positives and all their cells."""
        return drop


class AnchorLoss(ComputeLoss):
    """Co-teaching loss family for the anchor head: ``ComputeLoss`` split into assignment, per-positive selection
    terms and a loss on kept positives (``loss.py`` documents the interface).

    A dropped positive is ignored: its box and class terms leave the means, and (``drop_obj="ignore"``, the default)
    its cell leaves the objectness BCE (a kept positive on the same cell still counts), so it is neither a positive
    nor taught as background. ``drop_obj="background"`` teaches its cell as no object, ``"positive"`` still as an
    object (objectness target = its detached IoU, box and class dropped). With nothing dropped ``masked_loss``
    equals ``ComputeLoss`` exactly.
    """

    family = "anchor"
    has_objectness = True
    miss_rate = 0.0  # the share of objects the labels are believed to miss (missing.py; set by the criterion)
    signals = ("hard",)  # the paper's terms; Ultralytics' assigner-weighted ablation has no meaning here

    def decode(self, preds) -> list[torch.Tensor]:
        """Per-level raw predictions (B, na, ny, nx, 5 + nc)."""
        return self.raw_preds(preds)

    @torch.no_grad()
    def assign(self, p: list[torch.Tensor], batch: dict) -> AnchorAssignment:
        """Upstream ``build_targets``, flattened over levels."""
        pos = self.build_targets(p, self.targets_from_batch(batch, self.device))
        rows = torch.cat(pos.rows)
        images = torch.cat([ix[0] for ix in pos.indices])
        fg = torch.ones(rows.shape[0], dtype=torch.bool, device=self.device)
        soft = batch.get("soft_scores")
        return AnchorAssignment(pos, fg, rows, images, int(batch["cls"].shape[0]), int(p[0].shape[0]),
                                self.region_cells(p, batch), None if soft is None else soft.to(self.device).float(),
                                soft is not None)

    def region_cells(self, p: list[torch.Tensor], batch: dict) -> list[torch.Tensor] | None:
        """Per level, the (B, 1, ny, nx) cells whose centre lies in one of the image's ignore regions; None if none."""
        boxes, images = regions_to_pixels(batch, (1.0, 1.0))  # normalised xyxy
        if not len(boxes):
            return None
        out = []
        for pi in p:
            b, _, ny, nx = pi.shape[:4]
            gy, gx = torch.meshgrid(torch.arange(ny, device=self.device), torch.arange(nx, device=self.device),
                                    indexing="ij")
            pts = torch.stack([(gx.reshape(-1) + 0.5) / nx, (gy.reshape(-1) + 0.5) / ny], 1)
            out.append(points_in_regions(pts, boxes.to(self.device), images, b).view(b, 1, ny, nx))
        return out

    def _level_preds(self, p, a: AnchorAssignment):
        for i, pi in enumerate(p):
            b, an, gj, gi = a.pos.indices[i]
            yield i, pi, pi[b, an, gj, gi]

    @torch.no_grad()
    def peer_boxes(self, p, a: AnchorAssignment, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """The judging model's decoded boxes at ``a``'s positives as normalised xyxy of the input (M, 4), and its
        objectness × probability of each positive's labelled class (M,) (box correction, ``correction.py``)."""
        boxes, prob = [], []
        for i, pi, ps in self._level_preds(p, a):
            b, an, gj, gi = a.pos.indices[i]
            ny, nx = pi.shape[2:4]
            ps = ps.detach().float()
            pxy = ps[:, :2].sigmoid() * 2 - 0.5
            pwh = (ps[:, 2:4].sigmoid() * 2) ** 2 * a.pos.anchors[i]
            cx, cy = (gi + pxy[:, 0]) / nx, (gj + pxy[:, 1]) / ny
            w, h = pwh[:, 0] / nx, pwh[:, 1] / ny
            boxes.append(torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1))
            c = ps[:, 4].sigmoid()
            if self.nc > 1:
                c = c * ps[:, 5:].sigmoid().gather(1, a.pos.tcls[i][:, None]).view(-1)
            prob.append(c)
        return torch.cat(boxes), torch.cat(prob)

    @staticmethod
    def set_target_boxes(p, a: AnchorAssignment, boxes: torch.Tensor, moved: torch.Tensor) -> AnchorAssignment:
        """Replace the box target of every positive of a ``moved`` object (new boxes: normalised xyxy), in each
        positive's own frame (centre relative to its cell, size in grid units of its level)."""
        for i, pi in enumerate(p):
            rows = a.pos.rows[i]
            m = moved[rows]
            if not m.any():
                continue
            b, an, gj, gi = a.pos.indices[i]
            ny, nx = pi.shape[2:4]
            nb = boxes[rows[m]].to(a.pos.tbox[i].dtype)
            cx, cy = (nb[:, 0] + nb[:, 2]) / 2 * nx, (nb[:, 1] + nb[:, 3]) / 2 * ny
            w, h = (nb[:, 2] - nb[:, 0]) * nx, (nb[:, 3] - nb[:, 1]) * ny
            tb = a.pos.tbox[i].clone()
            tb[m] = torch.stack([cx - gi[m], cy - gj[m], w, h], 1)
            a.pos.tbox[i] = tb
        return a

    @torch.no_grad()
    def peer_class_probs(self, p, a: AnchorAssignment) -> torch.Tensor:
        """(M, C) the judging model's class probabilities at ``a``'s positives (class correction)."""
        return torch.cat([ps.detach().float()[:, 5:].sigmoid() for _, _, ps in self._level_preds(p, a)])

    def peer_confidence(self, p, a: AnchorAssignment) -> torch.Tensor:
        """(M,) the judging model's confidence that an object of any class is at each of ``a``'s positives:
        objectness × its best class probability (objectness alone with one class; ``extent_iou``)."""
        out = []
        for _, _, ps in self._level_preds(p, a):
            ps = ps.detach().float()
            c = ps[:, 4].sigmoid()
            out.append(c * ps[:, 5:].sigmoid().amax(1) if self.nc > 1 else c)
        return torch.cat(out)

    def set_class_targets(self, a: AnchorAssignment, targets: torch.Tensor, moved: torch.Tensor) -> AnchorAssignment:
        """Per target row soft class targets (``a.soft``): ``targets`` for ``moved`` objects, one-hot elsewhere (or
        the soft-distillation scores already there)."""
        if moved.any():
            base = a.soft if a.soft is not None else torch.nn.functional.one_hot(
                self._row_classes(a), self.nc).float()
            a.soft = torch.where(moved[:, None].to(base.device), targets.to(base), base)
        return a

    @staticmethod
    def _row_classes(a: AnchorAssignment) -> torch.Tensor:
        """(N,) class of every target row, from the positives (rows without positives: class 0, never used)."""
        cls = torch.zeros(a.n_targets, dtype=torch.long, device=a.fg_rows.device)
        cls[torch.cat(a.pos.rows)] = torch.cat(a.pos.tcls)
        return cls

    @torch.no_grad()
    def detections(self, p) -> torch.Tensor:
        """(B, N, 4 + nc) every cell-anchor's box (normalised xyxy of the input, decoded as upstream's ``Detect``) and
        class probability × objectness (objectness alone with one class, as ``confidence``) (box mining)."""
        out = []
        for i, pi in enumerate(p):
            bs, na, ny, nx, _ = pi.shape
            ps = pi.detach().float().sigmoid()
            yv, xv = torch.meshgrid(torch.arange(ny, device=ps.device, dtype=ps.dtype),
                                    torch.arange(nx, device=ps.device, dtype=ps.dtype), indexing="ij")
            cx, cy = (xv + ps[..., 0] * 2 - 0.5) / nx, (yv + ps[..., 1] * 2 - 0.5) / ny
            anchors = self.anchors[i].to(ps).view(1, na, 1, 1, 2)  # grid units
            w, h = (ps[..., 2] * 2) ** 2 * anchors[..., 0] / nx, (ps[..., 3] * 2) ** 2 * anchors[..., 1] / ny
            box = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1)
            score = ps[..., 5:] * ps[..., 4:5] if self.nc > 1 else ps[..., 4:5]
            out.append(torch.cat([box, score], -1).view(bs, -1, 4 + self.nc))
        return torch.cat(out, 1)

    @torch.no_grad()
    def confidence(self, p) -> list[torch.Tensor]:
        """Per level (B, 1, ny, nx): the best objectness × class probability over the cell's anchors."""
        out = []
        for pi in p:
            conf = pi[..., 4].detach().sigmoid()
            if self.nc > 1:
                conf = conf * pi[..., 5:].detach().sigmoid().amax(-1)
            out.append(conf.amax(1, keepdim=True))
        return out

    @staticmethod
    def with_background_ignored(a: AnchorAssignment, masks: list[torch.Tensor]) -> AnchorAssignment:
        """``a`` with the cells of ``masks`` (per level (B, 1, ny, nx) bool) out of the background BCE (kept positives
        there are still taught, as for ignore regions)."""
        a.regions = list(masks) if a.regions is None else [r | m for r, m in zip(a.regions, masks)]
        return a

    @torch.no_grad()
    def selection_terms(self, p, a: AnchorAssignment, batch: dict, signal: str = "hard") -> dict[str, torch.Tensor]:
        """The judging model's terms at ``a``'s positives: ``box`` 1 − CIoU, ``cls`` mean BCE vs the hard one-hot label
        (0 for nc = 1), ``obj`` BCE of objectness vs 1; each (M,) in ``a``'s order."""
        if signal != "hard":
            raise ValueError("the anchor head has only the paper's ('hard') selection terms")
        box, cls, obj = [], [], []
        for i, _, ps in self._level_preds(p, a):
            ps = ps.float()
            box.append(1.0 - self.pred_iou(ps, a.pos.anchors[i], a.pos.tbox[i]))
            obj.append(nn.functional.binary_cross_entropy_with_logits(ps[:, 4], torch.ones_like(ps[:, 4]),
                                                                      reduction="none"))
            if self.nc > 1:
                onehot = nn.functional.one_hot(a.pos.tcls[i], self.nc).float()
                cls.append(nn.functional.binary_cross_entropy_with_logits(ps[:, 5:], onehot, reduction="none").mean(-1))
            else:
                cls.append(torch.zeros_like(ps[:, 4]))
        return {"box": torch.cat(box), "cls": torch.cat(cls), "obj": torch.cat(obj)}

    def masked_loss(self, p, a: AnchorAssignment, keep: torch.Tensor | None = None, ignore: torch.Tensor | None = None,
                    keep_cls: torch.Tensor | None = None):
        """``ComputeLoss`` on the kept positives; ``ignore`` (B,) drops whole images (per-image co-teaching).

        ``keep_cls`` (M,), when given (``drop_terms=split``), keeps the class and objectness terms apart from the box
        term: ``keep`` then governs only the box regression, and a positive with its class kept but its box dropped
        is still taught as an object of its class (objectness target: its detached IoU, as upstream).

        Returns:
            loss (torch.Tensor): (3,) box, obj, cls (gains applied, not multiplied by batch size).
            items (dict[str, torch.Tensor]): Detached terms keyed by ``loss_names``.
        """
        dev = self.device
        lcls, lbox, lobj = (torch.zeros(1, device=dev) for _ in range(3))
        sizes = [ix[0].shape[0] for ix in a.pos.indices]
        every = torch.ones(sum(sizes), dtype=torch.bool, device=dev)
        box_all = every if keep is None else keep.bool()
        kept_all = box_all if keep_cls is None else keep_cls.bool()  # class + objectness
        if ignore is not None:
            kept_all = kept_all & ~ignore[a.fg_images]
            box_all = box_all & ~ignore[a.fg_images]
        for i, pi, ps in self._level_preds(p, a):
            b, an, gj, gi = a.pos.indices[i]
            lo, hi = sum(sizes[:i]), sum(sizes[: i + 1])
            kept, kept_box = kept_all[lo:hi], box_all[lo:hi]
            tobj = torch.zeros(pi.shape[:4], dtype=pi.dtype, device=dev)
            weight = torch.ones(pi.shape[:4], dtype=pi.dtype, device=dev)
            if a.regions is not None:
                weight[a.regions[i].expand_as(weight)] = 0.0  # background in an ignore region (positives reset below)
            if ignore is not None:
                weight[ignore] = 0.0  # every cell of a dropped image
            drop = ~kept if ignore is None else ~kept & ~ignore[b]  # dropped by selection (not with its image)
            if drop.any():
                cells = b[drop], an[drop], gj[drop], gi[drop]
                if self.drop_obj == "ignore":
                    weight[cells] = 0.0  # a dropped positive's cell leaves the BCE
                elif self.drop_obj == "positive":  # still an object (the public per-anchor fork); box and class dropped
                    with torch.no_grad():
                        iou_d = self.pred_iou(ps[drop], a.pos.anchors[i][drop], a.pos.tbox[i][drop])
                    tobj[cells] = unbiased_targets(iou_d.clamp(0).type(tobj.dtype), self.miss_rate)
                # "background": the cell keeps weight 1 and target 0, i.e. taught as no object
            iou_b = None
            if kept_box.any():
                iou_b = self.pred_iou(ps[kept_box], a.pos.anchors[i][kept_box], a.pos.tbox[i][kept_box])
                lbox += (1.0 - iou_b).mean()
            if kept.any():
                bk, ak, gjk, gik = b[kept], an[kept], gj[kept], gi[kept]
                psk = ps[kept]
                if iou_b is not None and (keep_cls is None or torch.equal(kept, kept_box)):
                    iou = iou_b  # the same positives (always, unless drop_terms=split): one IoU, as upstream
                else:
                    with torch.no_grad():
                        iou = self.pred_iou(psk, a.pos.anchors[i][kept], a.pos.tbox[i][kept])
                iou = iou.detach().clamp(0).type(tobj.dtype)
                if self.gr < 1:
                    iou = (1.0 - self.gr) + self.gr * iou
                if a.soft is not None and a.soft_obj:  # soft distillation: objectness × the teacher's confidence
                    iou = iou * a.soft[a.pos.rows[i][kept]].amax(-1).type(iou.dtype)
                weight[bk, ak, gjk, gik] = 1.0  # ... unless a kept positive shares it
                # missed objects (miss_rate): objectness is the term that teaches them as background (missing.py)
                tobj[bk, ak, gjk, gik] = unbiased_targets(iou, self.miss_rate)
                if self.nc > 1:
                    if a.soft is not None:  # soft distillation: the teacher's scores of the positive's target row
                        t = a.soft[a.pos.rows[i][kept]].type(psk.dtype)
                    else:
                        t = torch.zeros_like(psk[:, 5:])
                        t[range(int(kept.sum())), a.pos.tcls[i][kept]] = 1.0
                    lcls += self.BCEcls(psk[:, 5:], t)
            if keep is None and keep_cls is None and ignore is None and a.regions is None:  # upstream's mean
                lobj += self.BCEobj(pi[..., 4], tobj) * self.balance[i]
            else:
                bce = nn.functional.binary_cross_entropy_with_logits(
                    pi[..., 4], tobj, pos_weight=self.BCEobj.pos_weight, reduction="none")
                lobj += (bce * weight).sum() / weight.sum().clamp(min=1) * self.balance[i]
        lbox *= self.box_gain
        lobj *= self.obj_gain
        lcls *= self.cls_gain
        loss = torch.cat((lbox, lobj, lcls))
        return loss, dict(zip(self.loss_names, loss.detach()))

    def mutual_loss(self, p, peer, a: AnchorAssignment, where: str = "all") -> torch.Tensor:
        """(3,) box, obj, cls terms pulling ``p`` toward its ``peer``'s detached predictions (``mutual.py``).

        obj: the Bernoulli KL of every cell's objectness, a mean per level with the level's balance, as the
        objectness BCE; cls: the KL of the class scores at the positives, a mean per level, as the class BCE (none
        for one class). The box term is 0. Gains as the loss's; zero where the two models agree.
        ``where="background"``: objectness only at the cells that are no positive, and no class term.
        """
        lobj, lcls = torch.zeros(1, device=self.device), torch.zeros(1, device=self.device)
        for i, pi, ps in self._level_preds(p, a):
            qi = peer[i]
            b, an, gj, gi = a.pos.indices[i]
            kl = bernoulli_kl(pi[..., 4], qi[..., 4])
            if where == "background":
                off = torch.ones_like(kl)
                off[b, an, gj, gi] = 0.0
                kl = kl * off
            lobj += kl.mean() * self.balance[i]
            if where == "all" and self.nc > 1 and ps.shape[0]:
                lcls += bernoulli_kl(ps[:, 5:], qi[b, an, gj, gi][:, 5:]).mean()
        return torch.cat((torch.zeros(1, device=self.device), lobj * self.obj_gain, lcls * self.cls_gain))
