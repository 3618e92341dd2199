"""Selection over the whole mini-batch under DDP: every rank sees all ranks' candidates, in rank order.

With Ultralytics' DDP each rank holds a share of the mini-batch. Ranking each share alone would make the result
depend on the number of GPUs; instead the per-candidate selection terms are gathered, every rank ranks the same
concatenation (rank 0's candidates first, as one process would see a batch of its images followed by the next
rank's) and keeps its own slice. Without an initialised process group this is the identity.
"""

from __future__ import annotations

import torch
import torch.distributed as dist


def world_size() -> int:
    """Number of ranks of the default process group (1 when none is initialised)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def from_rank0(obj):
    """``obj`` as rank 0 holds it, on every rank (any picklable object; what other ranks pass is ignored).

    Every rank must call it at the same point. Without an initialised process group it returns ``obj``: the in-run
    refinement (``refine_every``) reviews on rank 0 alone and every rank trains on what that review decided.
    """
    if world_size() == 1:
        return obj
    box = [obj if dist.get_rank() == 0 else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_candidates(values: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, slice]:
    """Concatenate every rank's candidates and return this rank's slice of the result.

    Args:
        values (torch.Tensor): (n, T) this rank's per-candidate terms (n may differ between ranks).
        valid (torch.Tensor): (n,) bool, candidates that take part in the ranking.

    Returns:
        values (torch.Tensor): (N, T) all ranks' terms, rank 0 first.
        valid (torch.Tensor): (N,) bool.
        mine (slice): Where this rank's n candidates sit in the N.
    """
    n = values.shape[0]
    if world_size() == 1:
        return values, valid, slice(0, n)
    ws, rank = dist.get_world_size(), dist.get_rank()
    sizes = [torch.zeros(1, dtype=torch.long, device=values.device) for _ in range(ws)]
    dist.all_gather(sizes, torch.tensor([n], dtype=torch.long, device=values.device))
    sizes = [int(s) for s in sizes]
    m = max(sizes)
    pad = torch.cat([values.float(), values.new_zeros((m - n, values.shape[1]), dtype=torch.float)])
    pad_valid = torch.cat([valid.float(), valid.new_zeros(m - n, dtype=torch.float)])
    got = [torch.empty_like(pad) for _ in range(ws)]
    got_valid = [torch.empty_like(pad_valid) for _ in range(ws)]
    dist.all_gather(got, pad)
    dist.all_gather(got_valid, pad_valid)
    start = sum(sizes[:rank])
    all_values = torch.cat([g[:s] for g, s in zip(got, sizes)])
    all_valid = torch.cat([g[:s] for g, s in zip(got_valid, sizes)]).bool()
    return all_values, all_valid, slice(start, start + n)
