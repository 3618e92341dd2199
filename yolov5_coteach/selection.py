"""Small-loss selection of co-teaching, as pure tensor functions (no Ultralytics here).

Per-object co-teaching (the paper, Algorithm 1): each model is trained on the ``k = ceil((1 − r_e)·N)`` candidates
that its *peer* ranks lowest by the selection loss ``l_sel = λ_box·l_box + λ_cls·l_cls``. Candidates are positive
anchors (``select="anchor"``), ground-truth objects (``select="object"``: the anchors of each box are aggregated and
whole boxes are kept or dropped), or images (standard co-teaching, Han et al. 2018).
"""

from __future__ import annotations

import torch

from .schedule import num_keep


def select_small_loss(loss: torch.Tensor, rate: float, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Keep the ``ceil((1 − rate)·N)`` valid entries with the smallest loss, ranked over the whole tensor.

    Ranking is global over every element (the whole mini-batch), not per row. Ties are broken by position
    (stable sort), so the result is deterministic.

    Args:
        loss (torch.Tensor): Selection loss of any shape; entries where ``valid`` is False are ignored.
        rate (float): Forget rate r_e in [0, 1).
        valid (torch.Tensor, optional): Bool mask of the same shape marking the candidates (e.g. positive anchors).

    Returns:
        (torch.Tensor): Bool mask of ``loss``'s shape, True for kept candidates (always False where not valid).

    Examples:
        >>> select_small_loss(torch.tensor([0.3, 0.1, 0.9, 0.2]), 0.5)
        tensor([False,  True, False,  True])
    """
    flat = loss.detach().reshape(-1).float()
    v = torch.ones_like(flat, dtype=torch.bool) if valid is None else valid.reshape(-1).bool()
    idx = v.nonzero().squeeze(1)
    keep = torch.zeros_like(v)
    k = num_keep(int(idx.numel()), rate)
    if k:
        vals = flat[idx].nan_to_num(nan=float("inf"))  # a NaN loss ranks as the noisiest, never silently kept
        order = torch.sort(vals, stable=True).indices[:k]
        keep[idx[order]] = True
    return keep.view(loss.shape)


def aggregate_per_object(anchor_loss: torch.Tensor, gt_index: torch.Tensor, n_objects: int, reduce: str = "mean"):
    """Aggregate per-anchor losses into one loss per ground-truth object.

    Args:
        anchor_loss (torch.Tensor): (M,) loss of M positive anchors.
        gt_index (torch.Tensor): (M,) long, the object (row of the batch's targets) each anchor is assigned to.
        n_objects (int): Number of objects in the batch.
        reduce (str): ``"mean"``, ``"min"``, ``"max"`` or ``"sum"`` over each object's anchors.

    Returns:
        loss (torch.Tensor): (n_objects,) aggregated loss; 0 for objects without anchors.
        has_anchor (torch.Tensor): (n_objects,) bool, True for objects with at least one anchor.

    Examples:
        >>> aggregate_per_object(torch.tensor([1.0, 3.0, 5.0]), torch.tensor([0, 0, 2]), 3)
        (tensor([2., 0., 5.]), tensor([ True, False,  True]))
    """
    anchor_loss = anchor_loss.detach().float()
    count = torch.zeros(n_objects, device=anchor_loss.device).index_add_(0, gt_index, torch.ones_like(anchor_loss))
    has = count > 0
    if reduce in {"mean", "sum"}:
        out = torch.zeros(n_objects, device=anchor_loss.device).index_add_(0, gt_index, anchor_loss)
        if reduce == "mean":
            out = out / count.clamp(min=1)
    elif reduce in {"min", "max"}:
        fill = float("inf") if reduce == "min" else float("-inf")
        out = torch.full((n_objects,), fill, device=anchor_loss.device)
        out = out.scatter_reduce(0, gt_index, anchor_loss, reduce="amin" if reduce == "min" else "amax")
        out = torch.where(has, out, torch.zeros_like(out))
    else:
        raise ValueError(f"reduce must be one of mean, min, max, sum; got {reduce!r}")
    return out, has


def select_objects(
    anchor_loss: torch.Tensor, gt_index: torch.Tensor, n_objects: int, rate: float, reduce: str = "mean"
) -> torch.Tensor:
    """Per-object selection: keep the ``ceil((1 − rate)·N_obj)`` objects with the smallest aggregated loss.

    Args:
        anchor_loss (torch.Tensor): (M,) the peer's selection loss at M positive anchors.
        gt_index (torch.Tensor): (M,) long, object assigned to each anchor.
        n_objects (int): Number of objects in the batch; only objects with anchors are candidates.
        rate (float): Forget rate r_e.
        reduce (str): Aggregation over an object's anchors (see ``aggregate_per_object``).

    Returns:
        (torch.Tensor): (M,) bool, True for anchors whose object is kept.

    Examples:
        >>> select_objects(torch.tensor([0.1, 0.3, 2.0, 0.2]), torch.tensor([0, 0, 1, 2]), 3, 0.34)
        tensor([ True,  True, False,  True])
    """
    obj_loss, has = aggregate_per_object(anchor_loss, gt_index, n_objects, reduce)
    keep_obj = select_small_loss(obj_loss, rate, valid=has)
    return keep_obj[gt_index]


def select_images(anchor_loss: torch.Tensor, image_index: torch.Tensor, n_images: int, rate: float) -> torch.Tensor:
    """Per-image selection (standard co-teaching): keep the images whose mean positive loss is smallest.

    Args:
        anchor_loss (torch.Tensor): (M,) the peer's selection loss at M positive anchors.
        image_index (torch.Tensor): (M,) long, image of each anchor.
        n_images (int): Batch size; images without positives are always kept (they hold no label to doubt).
        rate (float): Forget rate r_e.

    Returns:
        (torch.Tensor): (n_images,) bool, True for kept images.

    Examples:
        >>> select_images(torch.tensor([0.1, 0.3, 2.0]), torch.tensor([0, 0, 1]), 3, 0.5)
        tensor([ True, False,  True])
    """
    img_loss, has = aggregate_per_object(anchor_loss, image_index, n_images, "mean")
    keep = select_small_loss(img_loss, rate, valid=has)
    return keep | ~has
