"""YOLOv5's ``ComputeLoss`` for the anchor-based head, on Ultralytics training batches.

Ported from ultralytics/yolov5 (AGPL-3.0) at commit 5081342f04fb287fc2e5f2b5a4e06752b7937b1c, ``utils/loss.py``
(``ComputeLoss.__init__``, ``__call__``, ``build_targets``; the focal-loss and autobalance options are not ported).
Differences from upstream:

- targets come from an Ultralytics batch (``batch_idx``, ``cls``, ``bboxes`` normalised xywh) instead of an (N, 6)
  tensor, and ``build_targets`` also returns the batch row of each positive (``Positives.rows``) so co-teaching can
  select whole objects;
- the gains are scaled as upstream's ``train.py`` does before its loss reads them: ``box × 3/nl``,
  ``cls × nc/80 · 3/nl``, ``obj × (imgsz/640)² · 3/nl`` (``scaled_gains``);
- the loss vector is ``(box, obj, cls)`` × batch size, returned with its detached items, as Ultralytics' losses.

With the same predictions and targets it equals upstream's loss exactly (``tests/test_anchor.py`` against a vendored
copy of upstream's class).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..compat import bbox_iou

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
                pxy, pwh, _, pcls = pi[b, a, gj, gi].split((2, 2, 1, self.nc), 1)
                pxy = pxy.sigmoid() * 2 - 0.5
                pwh = (pwh.sigmoid() * 2) ** 2 * pos.anchors[i]
                pbox = torch.cat((pxy, pwh), 1)
                iou = bbox_iou(pbox, pos.tbox[i], CIoU=True).squeeze(-1)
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
        return loss * bs, loss.detach()
