"""Score targets that do not inherit a label's looseness (issue 12, beyond the paper), as a pure tensor function.

Both heads teach an IoU-aware score: the anchor-free head's class target at a positive is its task-aligned
alignment, scaled so that each object's best positive gets its IoU with the label (Ultralytics' ``TaskAlignedAssigner``),
and the anchor head's objectness target is the positive's IoU with the label (upstream YOLOv5, ``gr`` 1). On a
loose box even a perfect detection has a low IoU with the label, so the object's targets are scaled down by how loose
its label is, a factor the image does not show: it is noise in the score target, and the score is what ranks the
detections in mAP (on the demo's default mix, seed 2, 50 epochs, the correlation between a matched val detection's
score and its IoU with the clean box was 0.60 after training on clean labels and 0.44 on the noisy ones).

``object_level_factors`` removes that per-object factor: each positive's target is divided by the largest target of
its object (its label-fit factor) and multiplied by the mean of that factor over the batch's objects, so the ranking
among one object's positives is kept, the overall scale of the targets is Ultralytics' (the balance between
positives and background is unchanged), and two objects whose labels fit the detections differently get the same
best target. The box regression and its weights are not touched.
"""

from __future__ import annotations

import torch


def object_level_factors(q: torch.Tensor, rows: torch.Tensor, n: int, eps: float = 1e-12) -> torch.Tensor:
    """The factor of each positive's score target that replaces its object's label-fit factor by the batch's mean.

    Args:
        q (torch.Tensor): (M,) each positive's score target (≥ 0).
        rows (torch.Tensor): (M,) the object (label row, ``0 … n-1``) of each positive.
        n (int): Number of objects in the batch.
        eps (float): An object whose largest target is at most this keeps its targets (factor 1).

    Returns:
        torch.Tensor: (M,) ``mean(m) / m[rows]``, ``m`` each object's largest ``q`` and the mean over the objects with
        a positive target: ``q ·`` it is the new target (1 everywhere when no object has one).

    Examples:
        >>> q = torch.tensor([0.8, 0.4, 0.2, 0.1])  # object 0: best 0.8; object 1: best 0.2 (a loose label)
        >>> f = object_level_factors(q, torch.tensor([0, 0, 1, 1]), 2)  # factors 0.8, 0.2 -> mean 0.5
        >>> f.tolist(), (q * f).tolist()
        ([0.625, 0.625, 2.5, 2.5], [0.5, 0.25, 0.5, 0.25])
    """
    if q.numel() == 0:
        return torch.ones_like(q)
    rows = rows.long()
    m = torch.zeros(n, dtype=q.dtype, device=q.device).scatter_reduce(0, rows, q, reduce="amax", include_self=False)
    has = m > eps
    if not has.any():
        return torch.ones_like(q)
    return torch.where(has[rows], m[has].mean() / m[rows].clamp(min=eps), torch.ones_like(q))
