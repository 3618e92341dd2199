"""Box and class correction by the peer (issue 12, beyond the paper), as pure tensor functions.

A loose box is mostly right: rather than only dropping it, its regression target moves toward where the *peer* sees
the object. For each labelled object the peer's predicted boxes at the object's positives are averaged (weighted by
the peer's probability of the labelled class there), and the target becomes

    t' = t + w · (b_peer − t),   w = strength · ramp · c_peer

only where the peer sees the object (``c_peer ≥ min_conf``, its mean class probability) at the labelled place
(``IoU(b_peer, t) ≥ min_iou``): a box the peer does not see is never moved. ``ramp`` follows the forget rate
(``r_e / r̂``), so an untrained peer is not listened to. Boxes are normalised xyxy of the network input.

That confidence gate moves the boxes the peer fits best, i.e. the labels that are already right. The ``agree`` gate
(``agreement_weights``) asks instead whether the two models agree with each other more than either agrees with the
label: ``gap = IoU(b_own, b_peer) − max(IoU(b_own, t), IoU(b_peer, t))``. A label the models can fit (a clean box)
has gap ≤ 0 and stays; a box whose edges are off in a way neither model can learn from the image (a loose box) has
two models that land on the same place away from it, gap > 0, and it moves toward the peer by
``strength · ramp · min(1, gap / margin)``. Measured, that feeds itself: each model's targets pulled toward its peer
make the two agree more, so the gap opens on clean boxes too (README, "Box correction by agreement"). ``agree-median``
measures each gap from the batch's median gap instead (when that is positive): only a box whose two models agree with
each other unusually well *for this batch* moves, and models that agree everywhere move nothing. ``agree-frozen``
breaks the loop: the gap is measured between two *judges*, frozen snapshots of both EMA models taken when the forget
rate reaches r̂, and the target moves toward the judges' mean box; the judges never see a moved target. A ``floor``
on the gap (``gap − floor``) keeps the many small positive gaps of clean boxes from moving them a little each.
"""

from __future__ import annotations

import torch

from .compat import bbox_iou


def object_boxes(boxes: torch.Tensor, weight: torch.Tensor, index: torch.Tensor, n: int):
    """Weighted mean box and mean weight per object over its positives.

    Args:
        boxes (torch.Tensor): (M, 4) the peer's predicted box at each positive.
        weight (torch.Tensor): (M,) the peer's probability of the positive's labelled class.
        index (torch.Tensor): (M,) long, object of each positive.
        n (int): Number of objects.

    Returns:
        box (torch.Tensor): (n, 4); zeros for objects without positives.
        conf (torch.Tensor): (n,) mean weight; 0 without positives.

    Examples:
        >>> b = torch.tensor([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 4.0, 4.0]])
        >>> object_boxes(b, torch.tensor([1.0, 3.0]), torch.tensor([0, 0]), 2)[0][0].tolist()
        [0.0, 0.0, 3.5, 3.5]
    """
    boxes, weight = boxes.detach().float(), weight.detach().float()
    wsum = torch.zeros(n, device=boxes.device).index_add_(0, index, weight)
    cnt = torch.zeros(n, device=boxes.device).index_add_(0, index, torch.ones_like(weight))
    acc = torch.zeros(n, 4, device=boxes.device).index_add_(0, index, boxes * weight[:, None])
    return acc / wsum.clamp(min=1e-9)[:, None], wsum / cnt.clamp(min=1)


def corrected_targets(target: torch.Tensor, peer: torch.Tensor, conf: torch.Tensor, strength: float,
                      min_conf: float = 0.5, min_iou: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """Blend each target box toward the peer's box where the peer sees it (module docstring).

    Args:
        target (torch.Tensor): (n, 4) labelled boxes, xyxy.
        peer (torch.Tensor): (n, 4) the peer's boxes (``object_boxes``).
        conf (torch.Tensor): (n,) the peer's confidence in each object's labelled class.
        strength (float): Blend weight at full confidence and full ramp (``strength · ramp``), in [0, 1].
        min_conf, min_iou: Gates: below either, the box is not moved.

    Returns:
        boxes (torch.Tensor): (n, 4) the new targets.
        moved (torch.Tensor): (n,) bool, the objects whose target moved.

    Examples:
        >>> t, p = torch.tensor([[0.0, 0.0, 10.0, 10.0]]), torch.tensor([[0.0, 0.0, 12.0, 10.0]])
        >>> corrected_targets(t, p, torch.tensor([0.8]), 0.5)[0].tolist()
        [[0.0, 0.0, 10.800000190734863, 10.0]]
    """
    moved = (conf >= min_conf) & (bbox_iou(target, peer, xywh=False).view(-1) >= min_iou)  # row i with row i
    w = (float(strength) * conf).clamp(0, 1) * moved
    return blend(target, peer, w), moved


def blend(target: torch.Tensor, peer: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``t + w·(b_peer − t)`` row by row."""
    return target + w[:, None] * (peer - target)


def agreement_weights(target: torch.Tensor, own: torch.Tensor, peer: torch.Tensor, strength: float, margin: float = 0.2,
                      min_iou: float = 0.5, center: bool = False, floor: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Blend weight of each target toward the peer's box under the ``agree`` gate (module docstring).

    Args:
        target (torch.Tensor): (n, 4) labelled boxes, xyxy.
        own (torch.Tensor): (n, 4) the model's own boxes of each object (``object_boxes``).
        peer (torch.Tensor): (n, 4) the peer's boxes of each object.
        strength (float): Weight at full ramp once ``gap ≥ floor + margin``, in [0, 1].
        margin (float): Gap (in IoU) above ``floor`` at which the full strength is reached.
        min_iou (float): The peer's box must still overlap the label this much (the same object).
        center (bool): Measure each gap from the batch's median gap (when positive) instead of from 0
            (``correct_gate="agree-median"``).
        floor (float): A gap up to this moves nothing; the weight is ``strength · min(1, (gap − floor) / margin)``.

    Returns:
        w (torch.Tensor): (n,) blend weights (0 where not moved).
        moved (torch.Tensor): (n,) bool, ``w > 0``.

    Examples:
        >>> t = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
        >>> b = torch.tensor([[0.0, 0.0, 8.0, 10.0]])
        >>> w, m = agreement_weights(t, b, b.clone(), 1.0)
        >>> round(float(w), 3), bool(m)  # both at IoU 0.8 with the label, 1.0 with each other: gap 0.2
        (1.0, True)
    """
    iou = lambda u, v: bbox_iou(u, v, xywh=False).view(-1)  # row i with row i
    i_op, i_ot, i_pt = iou(own, peer), iou(own, target), iou(peer, target)
    gap = i_op - torch.maximum(i_ot, i_pt)
    valid = (i_pt >= min_iou) & (i_ot > 0)
    if center and valid.any():  # a gap unusual for this batch: co-trained models that agree everywhere move nothing
        gap = gap - gap[valid].median().clamp(min=0)
    w = (float(strength) * ((gap - float(floor)) / max(float(margin), 1e-9))).clamp(0, float(strength)) * valid
    return w, w > 0


def object_class_probs(probs: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """(n, C) mean of the peer's class probabilities over each object's positives (zeros without positives)."""
    probs = probs.detach().float()
    cnt = torch.zeros(n, device=probs.device).index_add_(0, index, torch.ones(len(index), device=probs.device))
    acc = torch.zeros(n, probs.shape[1], device=probs.device).index_add_(0, index, probs)
    return acc / cnt.clamp(min=1)[:, None]


def corrected_classes(labels: torch.Tensor, peer_probs: torch.Tensor, strength: float, min_conf: float = 0.5):
    """Soft class targets: where the peer is confident (``max prob ≥ min_conf``) that an object is *another* class,
    its one-hot label is mixed with the peer's distribution, ``(1 − w)·onehot + w·p_peer`` with
    ``w = strength · max prob``; elsewhere the one-hot label.

    Returns:
        targets (torch.Tensor): (n, C).
        moved (torch.Tensor): (n,) bool, the objects whose class target changed.

    Examples:
        >>> t, m = corrected_classes(torch.tensor([0, 1]), torch.tensor([[0.1, 0.9], [0.2, 0.7]]), 1.0)
        >>> [[round(v, 2) for v in r] for r in t.tolist()], m.tolist()
        ([[0.19, 0.81], [0.0, 1.0]], [True, False])
    """
    onehot = torch.nn.functional.one_hot(labels.long(), peer_probs.shape[1]).to(peer_probs.dtype)
    conf, top = peer_probs.max(1)
    moved = (conf >= min_conf) & (top != labels.long())
    w = (float(strength) * conf).clamp(0, 1) * moved
    return onehot + w[:, None] * (peer_probs - onehot), moved
