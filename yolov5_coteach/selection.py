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


def select_small_loss_per_group(
    loss: torch.Tensor, rate: float, valid: torch.Tensor | None = None, groups: torch.Tensor | None = None
) -> torch.Tensor:
    """``select_small_loss`` within each group (e.g. each labelled class) instead of over the whole tensor.

    Every group keeps ``ceil((1 − rate)·N_g)`` of its own valid entries, so a group whose clean entries have larger
    losses than the others' (a small, hard class) loses no more than the forget rate of them; a global ranking can drop
    most of such a group and none of the rest (issue 15: 60 % of one class, 1 % of the others, on labels with no
    noisy box at all). ``groups`` None is the global ranking.

    Args:
        loss (torch.Tensor): Selection loss of any shape.
        rate (float): Forget rate r_e in [0, 1).
        valid (torch.Tensor, optional): Bool mask of the candidates.
        groups (torch.Tensor, optional): Integer group of every entry, ``loss``'s shape.

    Returns:
        (torch.Tensor): Bool keep mask of ``loss``'s shape.

    Examples:
        >>> loss = torch.tensor([0.1, 0.2, 0.3, 0.4, 5.0, 6.0, 7.0, 8.0])
        >>> select_small_loss(loss, 0.25).tolist()
        [True, True, True, True, True, True, False, False]
        >>> select_small_loss_per_group(loss, 0.25, groups=torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])).tolist()
        [True, True, True, False, True, True, True, False]
    """
    if groups is None:
        return select_small_loss(loss, rate, valid)
    flat = loss.reshape(-1)
    g = groups.reshape(-1)
    v = torch.ones_like(flat, dtype=torch.bool) if valid is None else valid.reshape(-1).bool()
    keep = torch.zeros_like(v)
    for c in torch.unique(g[v]).tolist():
        keep |= select_small_loss(flat, rate, v & (g == c))
    return keep.view(loss.shape)


def center_per_group(
    loss: torch.Tensor, valid: torch.Tensor | None = None, groups: torch.Tensor | None = None, min_count: int = 8
) -> torch.Tensor:
    """Each entry's loss divided by the median of its group's valid losses (a class's typical loss becomes 1).

    Ranking the centred losses over the whole batch (``select_small_loss``) drops what is unusually bad *for its
    class*: a hard class whose clean boxes all have large losses is no longer the first to go, yet a class with more
    noisy boxes than the others still loses more of them (unlike a quota per class, ``select_small_loss_per_group``).
    A group with fewer than ``min_count`` valid entries, too few for a median, is divided by the median of all valid
    entries instead. A NaN loss stays NaN (it ranks as the noisiest).

    Args:
        loss (torch.Tensor): Non-negative selection loss of any shape.
        valid (torch.Tensor, optional): Bool mask of the candidates.
        groups (torch.Tensor, optional): Integer group of every entry, ``loss``'s shape; None: one group.
        min_count (int): Fewest valid entries for a group to use its own median.

    Returns:
        (torch.Tensor): Float tensor of ``loss``'s shape (entries that are not valid: unchanged).

    Examples:
        >>> loss = torch.tensor([1.0, 2.0, 3.0, 10.0, 20.0, 90.0])
        >>> groups = torch.tensor([0, 0, 0, 1, 1, 1])
        >>> select_small_loss(loss, 1 / 3).tolist()  # the global ranking drops the class with larger losses
        [True, True, True, True, False, False]
        >>> center_per_group(loss, groups=groups, min_count=3).tolist()
        [0.5, 1.0, 1.5, 0.5, 1.0, 4.5]
        >>> select_small_loss(center_per_group(loss, groups=groups, min_count=3), 1 / 3).tolist()
        [True, True, False, True, True, False]
    """
    flat = loss.detach().reshape(-1).float()
    v = torch.ones_like(flat, dtype=torch.bool) if valid is None else valid.reshape(-1).bool()
    v = v & ~flat.isnan()
    out = flat.clone()
    if not v.any():
        return out.view(loss.shape)
    eps = 1e-12
    overall = flat[v].median().clamp(min=eps)
    if groups is None:
        out[v] = flat[v] / overall
        return out.view(loss.shape)
    g = groups.reshape(-1)
    for c in torch.unique(g[v]).tolist():
        m = v & (g == c)
        n = int(m.sum())
        med = flat[m].median().clamp(min=eps) if n >= min_count else overall
        out[m] = flat[m] / med
    return out.view(loss.shape)


def size_edges(wh: torch.Tensor, strata: int) -> torch.Tensor:
    """(strata − 1,) edges splitting boxes into ``strata`` equal-count size strata by the square root of their area.

    Computed once on the train labels (normalised ``w h``), so every mini-batch, every DDP rank and the review cut
    at the same sizes.

    Examples:
        >>> size_edges(torch.tensor([[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [0.4, 0.4]]), 2).tolist()
        [0.25]
    """
    side = (wh[:, 0].float() * wh[:, 1].float()).clamp(min=0).sqrt()
    if strata <= 1 or not len(side):
        return torch.zeros(0)
    return torch.quantile(side, torch.arange(1, strata, dtype=torch.float32) / strata)


def strata_groups(classes: torch.Tensor, wh: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(n,) long group of each box for the class-centred ranking: its class crossed with its size stratum.

    Small boxes of any class have larger losses (a few pixels off is a large share of their IoU, and the models are
    less sure of them), so a median per class alone still spends the forget rate on a class's smallest boxes; a
    median per (class, size stratum) compares each box with boxes of its class *and* size.

    Args:
        classes (torch.Tensor): (n,) labelled classes.
        wh (torch.Tensor): (n, 2) normalised box widths and heights.
        edges (torch.Tensor): Size edges (``size_edges``); empty: the classes unchanged.

    Examples:
        >>> wh = torch.tensor([[0.1, 0.1], [0.3, 0.3], [0.1, 0.1], [0.3, 0.3]])
        >>> strata_groups(torch.tensor([0, 0, 1, 1]), wh, torch.tensor([0.25])).tolist()
        [0, 1, 2, 3]
    """
    classes = classes.long()
    if not len(edges):
        return classes
    side = (wh[:, 0].float() * wh[:, 1].float()).clamp(min=0).sqrt()
    return classes * (len(edges) + 1) + torch.bucketize(side, edges.to(side.device))


def scale_drops(keep: torch.Tensor, score: torch.Tensor, valid: torch.Tensor, classes: torch.Tensor,
                scales: torch.Tensor) -> torch.Tensor:
    """Give back all but a share of each class's drops: of the valid candidates of class c that ``keep`` drops, only
    the ``round(scales[c] · D_c)`` with the largest scores stay dropped (``class_rates``, ``class_rates.py``).

    The ranking that chose the drops (over the whole batch, class-centred or not) still decides *which* boxes of a
    class go first; the scale only decides how many of them. Classes outside ``scales`` keep all their drops.

    Examples:
        >>> keep = torch.tensor([True, False, False, True, False, False])
        >>> score = torch.tensor([0.1, 0.9, 0.8, 0.1, 0.7, 0.95])
        >>> classes = torch.tensor([0, 0, 0, 1, 1, 1])
        >>> scale_drops(keep, score, torch.ones(6, dtype=torch.bool), classes, torch.tensor([1.0, 0.5])).tolist()
        [True, False, False, True, True, False]
    """
    out = keep.clone()
    drop = valid.bool() & ~keep.bool()
    classes = classes.long().reshape(-1)
    for c in torch.unique(classes[drop]).tolist():
        if not 0 <= c < len(scales) or float(scales[c]) >= 1.0:
            continue
        idx = (drop & (classes == c)).nonzero().squeeze(1)
        n_drop = int(float(scales[c]) * len(idx) + 0.5)
        order = torch.sort(score[idx].detach().float().nan_to_num(nan=float("inf")), descending=True, stable=True)
        out[idx[order.indices[n_drop:]]] = True
    return out


def keep_unless_both_drop(keep_a: torch.Tensor, valid_a: torch.Tensor, keep_b: torch.Tensor,
                          valid_b: torch.Tensor) -> torch.Tensor:
    """Joint verdict of two judges on the same candidates: a candidate is dropped only when *both* drop it.

    Judge ``a`` drops a candidate it ranked (``valid_a``) and did not keep; a candidate a judge could not rank (no
    positive anchor in that model) counts as not dropped by it, so it is kept. With two independent rankings of
    clean labels at forget rate r, about r² of the candidates are dropped instead of r; a box both models find
    wrong still goes (``drop_rule=both``, issue 15).

    Examples:
        >>> k_a, k_b = torch.tensor([True, False, False, True]), torch.tensor([False, False, True, True])
        >>> valid = torch.tensor([True, True, True, True])
        >>> keep_unless_both_drop(k_a, valid, k_b, valid).tolist()
        [True, False, True, True]
        >>> keep_unless_both_drop(k_a, valid, k_b, torch.tensor([True, False, True, True])).tolist()  # b can't rank 2
        [True, True, True, True]
    """
    drop_a = valid_a.bool() & ~keep_a.bool()
    drop_b = valid_b.bool() & ~keep_b.bool()
    return ~(drop_a & drop_b)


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


def normalized_rank(score: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Rank of each valid entry among the valid ones, scaled to [0, 1] (0 = smallest; NaN ranks largest).

    Ties are broken by position (stable), as in ``select_small_loss``. Invalid entries get 0.

    Examples:
        >>> normalized_rank(torch.tensor([0.3, 0.1, 0.9]))
        tensor([0.5000, 0.0000, 1.0000])
    """
    flat = score.detach().reshape(-1).float().nan_to_num(nan=float("inf"))
    v = torch.ones_like(flat, dtype=torch.bool) if valid is None else valid.reshape(-1).bool()
    idx = v.nonzero().squeeze(1)
    out = torch.zeros_like(flat)
    if idx.numel():
        order = torch.sort(flat[idx], stable=True).indices
        r = torch.empty_like(order, dtype=torch.float)
        r[order] = torch.arange(idx.numel(), device=flat.device, dtype=torch.float)
        out[idx] = r / max(idx.numel() - 1, 1)
    return out.view(score.shape)


COMBINES = ("sum", "max-rank")


def aggregate_terms(
    terms: dict[str, torch.Tensor],
    weights: dict[str, float],
    index: torch.Tensor | None = None,
    n: int | None = None,
    reduce: str = "mean",
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Each term taking part (the keys of ``weights``) reduced over a candidate's anchors.

    Returns:
        per_term (dict[str, torch.Tensor]): Term → (n,) per candidate ((M,) per anchor when ``index`` is None).
        valid (torch.Tensor): Bool, candidates with at least one anchor.
    """
    if not weights:
        raise ValueError("candidate_scores needs at least one term")
    per_term, valid = {}, None
    for t in weights:
        v = terms[t].detach().float()
        if index is not None:
            v, valid = aggregate_per_object(v, index, n, reduce)
        per_term[t] = v
    if valid is None:
        valid = torch.ones_like(v, dtype=torch.bool)
    return per_term, valid


def combine_terms(
    per_term: dict[str, torch.Tensor], weights: dict[str, float], valid: torch.Tensor, combine: str = "sum"
) -> torch.Tensor:
    """One score per candidate from its aggregated terms: ``sum`` (Σ λ_t·l_t) or ``max-rank`` (worst per-term rank).

    The ranks of ``max-rank`` are taken among all candidates given, so the caller decides what "the batch" is (under
    DDP, every rank's candidates: ``distributed.gather_candidates``). 0 where ``valid`` is False.
    """
    if combine not in COMBINES:
        raise ValueError(f"combine must be one of {COMBINES}, got {combine!r}")
    if combine == "sum":
        score = sum(float(weights[t]) * v for t, v in per_term.items())
    else:
        score = torch.stack([normalized_rank(v, valid) for v in per_term.values()]).amax(0)
    return torch.where(valid, score, torch.zeros_like(score))


def candidate_scores(
    terms: dict[str, torch.Tensor],
    weights: dict[str, float],
    index: torch.Tensor | None = None,
    n: int | None = None,
    reduce: str = "mean",
    combine: str = "sum",
) -> tuple[torch.Tensor, torch.Tensor]:
    """One selection score per candidate (anchor, object or image) from per-anchor loss terms.

    Each term is first aggregated over a candidate's anchors (``aggregate_per_object``), then the terms are combined:

    - ``sum``: ``Σ_t λ_t · l_t``, the paper's ``l_sel = λ_box·l_box + λ_cls·l_cls`` (with ``reduce="mean"`` this
      equals the mean of the per-anchor l_sel);
    - ``max-rank``: each term is ranked among the batch's candidates (``normalized_rank``) and a candidate scores
      its worst rank: a box is suspect when *either* its box or its class disagrees with the peer. Scale-free, so
      no λ balances terms of different units (the λ are ignored; only which terms take part matters).

    Args:
        terms (dict[str, torch.Tensor]): Per-anchor terms, each (M,); only keys in ``weights`` are used.
        weights (dict[str, float]): λ per term taking part.
        index (torch.Tensor, optional): (M,) long, candidate of each anchor; None: every anchor is a candidate.
        n (int, optional): Number of candidates (required with ``index``).
        reduce (str): Aggregation over a candidate's anchors: mean, min, max or sum.
        combine (str): ``sum`` or ``max-rank``.

    Returns:
        score (torch.Tensor): (n,) or (M,) score, larger = more likely noisy; 0 where a candidate has no anchor.
        valid (torch.Tensor): Bool, candidates with at least one anchor.

    Examples:
        >>> t = {"box": torch.tensor([0.1, 0.5, 0.3]), "cls": torch.tensor([0.9, 0.1, 0.2])}
        >>> candidate_scores(t, {"box": 1.0, "cls": 1.0}, combine="max-rank")[0]
        tensor([1.0000, 1.0000, 0.5000])
    """
    per_term, valid = aggregate_terms(terms, weights, index, n, reduce)
    return combine_terms(per_term, weights, valid, combine), valid
