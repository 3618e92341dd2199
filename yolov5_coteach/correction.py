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
make the two agree more, so the gap opens on clean boxes too (benchmarks/README.md, "Box correction by
agreement"). ``agree-median`` measures each gap from the batch's median gap instead (when that is positive): only a
box whose two models agree with each other unusually well *for this batch* moves, and models that agree everywhere
move nothing. ``agree-frozen`` breaks the loop: the gap is measured between two *judges*, frozen snapshots of both
EMA models taken when the forget rate reaches r̂, and the target moves toward the judges' mean box; the judges never
see a moved target. A ``floor`` on the gap (``gap − floor``) keeps the many small positive gaps of clean boxes
from moving them a little each.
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


def object_class_max(probs: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """(n, C) the largest class probability over each object's positives (zeros without positives): what the model's
    best anchor on the object, i.e. its detection, says. The mean over the positives is far lower: the assigner's
    positives include weak anchors, and on the demo's wrong-0.3 labels at epoch 16 no box's mean reached 0.27 while
    the best anchors reach 0.66.

    Examples:
        >>> m = object_class_max(torch.tensor([[0.2, 0.1], [0.6, 0.3], [0.1, 0.9]]), torch.tensor([0, 0, 2]), 3)
        >>> [[round(v, 2) for v in r] for r in m.tolist()]
        [[0.6, 0.3], [0.0, 0.0], [0.1, 0.9]]
    """
    probs = probs.detach().float()
    out = torch.zeros(n, probs.shape[1], device=probs.device)
    return out.scatter_reduce_(0, index.long()[:, None].expand_as(probs), probs, reduce="amax", include_self=True)


def agreed_other_class(labels: torch.Tensor, own_probs: torch.Tensor, peer_probs: torch.Tensor,
                       min_conf: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The class both models name for each object, and where that is *another* class than the label with at least
    ``min_conf`` from each model (the pair's agreement that class correction and relabelling act on).

    Args:
        labels (torch.Tensor): (n,) labelled class per object.
        own_probs, peer_probs (torch.Tensor): (n, C) each model's class probabilities per object, each its best
            positive on the object (``object_class_max``): what its detection says.
        min_conf (float): Probability both models need for the other class.

    Returns:
        classes (torch.Tensor): (n,) long, the model's most probable class per object.
        agreed (torch.Tensor): (n,) bool, both name that class, it is not the label, both at ≥ ``min_conf``.
    """
    p_own, c_own = own_probs.max(1)
    p_peer, c_peer = peer_probs.max(1)
    return c_own, (c_own == c_peer) & (c_own != labels.long()) & (torch.minimum(p_own, p_peer) >= min_conf)


def corrected_classes(labels: torch.Tensor, own_probs: torch.Tensor, peer_probs: torch.Tensor, strength: float,
                      min_conf: float = 0.3):
    """Soft class targets: where both models name the same other class (``agreed_other_class``), the one-hot label
    moves toward it, ``(1 − w)·onehot(label) + w·onehot(c)`` with ``w = strength``; elsewhere the one-hot label.

    Returns:
        targets (torch.Tensor): (n, C).
        moved (torch.Tensor): (n,) bool, the objects whose class target changed.

    Examples:
        >>> p = torch.tensor([[0.1, 0.9], [0.2, 0.7], [0.6, 0.2]])
        >>> t, m = corrected_classes(torch.tensor([0, 1, 0]), p, p, 0.25)
        >>> [[round(v, 2) for v in r] for r in t.tolist()], m.tolist()
        ([[0.75, 0.25], [0.0, 1.0], [1.0, 0.0]], [True, False, False])
        >>> corrected_classes(torch.tensor([0, 1, 0]), p.flip(1), p, 0.25)[1].tolist()  # the two models disagree
        [False, False, False]
    """
    cls, moved = agreed_other_class(labels, own_probs, peer_probs, min_conf)
    n_cls = peer_probs.shape[1]
    onehot = torch.nn.functional.one_hot(labels.long(), n_cls).to(peer_probs.dtype)
    w = float(strength) * moved.to(peer_probs.dtype)
    return onehot + w[:, None] * (torch.nn.functional.one_hot(cls, n_cls).to(peer_probs.dtype) - onehot), moved


def dropped_objects(keep: torch.Tensor, rows: torch.Tensor, n: int) -> torch.Tensor:
    """(n,) bool, the objects a selection drops: at least one positive, and none of them kept.

    Args:
        keep (torch.Tensor): (M,) bool, the keep verdict of each positive.
        rows (torch.Tensor): (M,) the object (target row) of each positive.
        n (int): Objects in the batch.

    Examples:
        >>> dropped_objects(torch.tensor([True, False, False]), torch.tensor([0, 1, 1]), 3).tolist()
        [False, True, False]
    """
    pos = torch.zeros(n, dtype=torch.long, device=rows.device).index_add_(0, rows, torch.ones_like(rows))
    kept = torch.zeros(n, dtype=torch.long, device=rows.device).index_add_(0, rows, keep.long())
    return (pos > 0) & (kept == 0)


def relabel_dropped(labels: torch.Tensor, dropped: torch.Tensor, own_probs: torch.Tensor, peer_probs: torch.Tensor,
                    min_conf: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """New classes for dropped objects that *both* models name as the same other class (``relabel_conf``).

    A wrong-class box has the right extent: once the selection drops it, it can be trained under the class the two
    models agree on instead of being ignored. An object moves only where it was dropped, both models' most probable
    class (its best positive's, ``object_class_max``) is the same, differs from the label, and each model gives it at
    least ``min_conf``; everything else keeps its label (and its verdict).

    Args:
        labels (torch.Tensor): (n,) labelled class per object.
        dropped (torch.Tensor): (n,) bool, the objects the selection dropped (``dropped_objects``).
        own_probs, peer_probs (torch.Tensor): (n, C) each model's class probabilities per object
            (``object_class_max``).
        min_conf (float): Probability both models need for the new class.

    Returns:
        classes (torch.Tensor): (n,) long, the class to train each object on.
        moved (torch.Tensor): (n,) bool, the relabelled objects (to be kept, under their new class).

    Examples:
        >>> p = torch.tensor([[0.1, 0.8], [0.1, 0.8], [0.1, 0.8], [0.7, 0.2]])
        >>> q = torch.tensor([[0.2, 0.6], [0.1, 0.4], [0.2, 0.6], [0.1, 0.9]])
        >>> c, m = relabel_dropped(torch.tensor([0, 0, 0, 0]), torch.tensor([True, True, False, True]), p, q)
        >>> c.tolist(), m.tolist()
        ([1, 0, 0, 0], [True, False, False, False])
    """
    cls, agreed = agreed_other_class(labels, own_probs, peer_probs, min_conf)
    moved = dropped.bool() & agreed
    return torch.where(moved, cls, labels.long()), moved


def best_positive_boxes(boxes: torch.Tensor, prob: torch.Tensor, index: torch.Tensor, n: int):
    """Each object's box at its best positive (the one with the highest ``prob``, its detection) and that ``prob``.

    Args:
        boxes (torch.Tensor): (M, 4) a model's predicted box at each positive.
        prob (torch.Tensor): (M,) its probability of the positive's labelled class.
        index (torch.Tensor): (M,) long, object of each positive.
        n (int): Number of objects.

    Returns:
        box (torch.Tensor): (n, 4), zeros for objects without positives; a tie goes to the later positive.
        conf (torch.Tensor): (n,) the best probability, 0 without positives.

    Examples:
        >>> b = torch.tensor([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 4.0, 4.0], [1.0, 1.0, 3.0, 3.0]])
        >>> box, conf = best_positive_boxes(b, torch.tensor([0.2, 0.7, 0.4]), torch.tensor([0, 0, 2]), 3)
        >>> box.tolist(), [round(c, 2) for c in conf.tolist()]
        ([[0.0, 0.0, 4.0, 4.0], [0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 3.0, 3.0]], [0.7, 0.0, 0.4])
    """
    boxes, prob, index = boxes.detach().float(), prob.detach().float(), index.long()
    conf = torch.zeros(n, device=prob.device).scatter_reduce_(0, index, prob, reduce="amax", include_self=True)
    if len(prob) == 0:
        return torch.zeros(n, 4, device=prob.device), conf
    pos = torch.arange(len(prob), device=prob.device)
    best = torch.where(prob >= conf[index], pos, torch.full_like(pos, -1))  # deterministic: the last of the best
    at = torch.full((n,), -1, dtype=torch.long, device=prob.device).scatter_reduce_(0, index, best, reduce="amax")
    return torch.where((at >= 0)[:, None], boxes[at.clamp(min=0)], 0.0), conf


def rebox_dropped(target: torch.Tensor, dropped: torch.Tensor, own_box: torch.Tensor, own_conf: torch.Tensor,
                  peer_box: torch.Tensor, peer_conf: torch.Tensor, min_conf: float = 0.5, agree_iou: float = 0.7,
                  min_iou: float = 0.4) -> tuple[torch.Tensor, torch.Tensor]:
    """New boxes for dropped objects that *both* models detect as their labelled class (``rebox_conf``).

    The per-object selection drops a box for its class term or for its box term. Where both models detect the
    labelled class on it with at least ``min_conf`` (each its best positive, ``best_positive_boxes``), the class is not
    what they doubt: the box's extent is (a loose box, mostly right). Such a box is kept, trained on the pair's mean
    box instead of being ignored, where the two detections agree with each other (IoU ≥ ``agree_iou``) and their mean
    still covers the label (IoU ≥ ``min_iou``: the same object). A box neither detects, or one they disagree on, stays
    dropped; a kept box is never moved.

    Args:
        target (torch.Tensor): (n, 4) labelled boxes, xyxy.
        dropped (torch.Tensor): (n,) bool, the objects the selection dropped (``dropped_objects``).
        own_box, peer_box (torch.Tensor): (n, 4) each model's detection of each object (``best_positive_boxes``).
        own_conf, peer_conf (torch.Tensor): (n,) each model's probability of the labelled class there.
        min_conf, agree_iou, min_iou: The gates above.

    Returns:
        boxes (torch.Tensor): (n, 4) the targets: the pair's mean box where moved, the label elsewhere.
        moved (torch.Tensor): (n,) bool, the objects kept with a new box.

    Examples:
        >>> t = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]])
        >>> b = torch.tensor([[1.0, 1.0, 9.0, 9.0], [1.0, 1.0, 9.0, 9.0]])
        >>> c = torch.tensor([0.8, 0.8])
        >>> boxes, moved = rebox_dropped(t, torch.tensor([True, False]), b, c, b, c)
        >>> boxes.tolist(), moved.tolist()
        ([[1.0, 1.0, 9.0, 9.0], [0.0, 0.0, 10.0, 10.0]], [True, False])
    """
    iou = lambda u, v: bbox_iou(u, v, xywh=False).view(-1)  # row i with row i  # noqa: E731
    mean = (own_box.float() + peer_box.float()) / 2
    target = target.float()
    moved = (dropped.bool() & (torch.minimum(own_conf, peer_conf) >= min_conf)
             & (iou(own_box.float(), peer_box.float()) >= agree_iou) & (iou(mean, target) >= min_iou))
    return torch.where(moved[:, None], mean, target), moved


def confirmed_extents(target: torch.Tensor, dropped: torch.Tensor, own_box: torch.Tensor, own_conf: torch.Tensor,
                      peer_box: torch.Tensor, peer_conf: torch.Tensor, min_conf: float = 0.5,
                      min_iou: float = 0.7) -> torch.Tensor:
    """(n,) bool, the dropped objects whose *extent* both models confirm (``extent_iou``).

    A dropped box is ignored whole, but a wrong-class box has the right extent, and a clean box the selection drops
    for being hard is right in both. Where each model's most confident positive on the object (``best_positive_boxes``
    on its confidence in *any* class) is at least ``min_conf`` and its box covers the label at IoU ≥ ``min_iou``, both
    see an object there with that extent: the box terms are kept, the class terms stay ignored (the class is what is
    in doubt). A hallucinated box (nothing there to be confident of) or a loose one (the detections do not cover the
    label tightly) stays dropped whole.

    Args:
        target (torch.Tensor): (n, 4) labelled boxes, xyxy.
        dropped (torch.Tensor): (n,) bool, the objects the selection dropped (``dropped_objects``).
        own_box, peer_box (torch.Tensor): (n, 4) each model's detection of each object, xyxy.
        own_conf, peer_conf (torch.Tensor): (n,) each model's confidence there, in any class.
        min_conf, min_iou: The gates above.

    Examples:
        >>> t = torch.tensor([[0.0, 0.0, 10.0, 10.0]]).repeat(3, 1)
        >>> b = torch.tensor([[0.0, 0.0, 10.0, 9.0], [0.0, 0.0, 10.0, 9.0], [0.0, 0.0, 10.0, 6.0]])
        >>> c = torch.tensor([0.9, 0.3, 0.9])
        >>> confirmed_extents(t, torch.tensor([True, True, True]), b, c, b, c).tolist()  # IoU 0.9 / 0.9 / 0.6
        [True, False, False]
    """
    iou = lambda u, v: bbox_iou(u, v, xywh=False).view(-1)  # row i with row i  # noqa: E731
    target = target.float()
    return (dropped.bool() & (torch.minimum(own_conf, peer_conf) >= min_conf)
            & (iou(own_box.float(), target) >= min_iou) & (iou(peer_box.float(), target) >= min_iou))
