"""Selection under DDP: two gloo processes on CPU keep exactly what one process keeps on the whole batch."""

import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from yolov5_coteach.config import CoTeachConfig
from yolov5_coteach.criterion import select_over_batch

# 9 candidates of one mini-batch: rank 0 holds the first 4 (its images), rank 1 the other 5.
BOX = torch.tensor([0.10, 0.90, 0.30, 0.20, 0.80, 0.05, 0.60, 0.40, 0.70])
CLS = torch.tensor([0.50, 0.10, 0.20, 0.90, 0.30, 0.40, 0.05, 0.10, 0.15])
VALID = torch.tensor([True, True, True, True, False, True, True, True, True])
SPLIT = 4
GROUPS = torch.tensor([0, 1, 1, 0, 1, 1, 0, 1, 0])  # labelled classes (select_balance=class)
CFGS = [CoTeachConfig(), CoTeachConfig(select_combine="max-rank"), CoTeachConfig(select_balance="class"),
        CoTeachConfig(select_balance="median")]


def _groups(cfg, sl=slice(None)):
    return GROUPS[sl] if cfg.select_balance != "none" else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, port, out):
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    sl = slice(0, SPLIT) if rank == 0 else slice(SPLIT, None)
    for i, cfg in enumerate(CFGS):
        out[rank, i, sl.start or 0: (sl.start or 0) + len(BOX[sl])] = select_over_batch(
            {"box": BOX[sl], "cls": CLS[sl]}, VALID[sl], 0.3, cfg, _groups(cfg, sl)
        ).to(torch.uint8)
    dist.barrier()
    dist.destroy_process_group()


def test_single_process_reference_by_hand():
    # l_sel = 0.05 box + 0.3 cls: 0.155, 0.075, 0.075, 0.28, (4 invalid), 0.1225, 0.045, 0.05, 0.08.
    # k = ceil(0.7 * 8 valid) = 6 kept: the two largest, candidates 3 (0.28) and 0 (0.155), are dropped; 4 never kept.
    # Rank 0 alone would drop only 3 (k = ceil(0.7 * 4) = 3) and rank 1 alone its largest, 5 (0.1225).
    keep = select_over_batch({"box": BOX, "cls": CLS}, VALID, 0.3, CFGS[0])
    assert keep.tolist() == [False, True, True, False, False, True, True, True, True]
    # per class: class 0 = candidates 0, 3, 6, 8 (0.155, 0.28, 0.045, 0.08) keeps ceil(0.7 * 4) = 3, dropping 3;
    # class 1 = 1, 2, 5, 7 valid (0.075, 0.075, 0.1225, 0.05) keeps 3, dropping 5 — candidate 0 is kept now
    keep = select_over_batch({"box": BOX, "cls": CLS}, VALID, 0.3, CFGS[2], GROUPS)
    assert keep.tolist() == [True, True, True, False, False, False, True, True, True]


@pytest.mark.parametrize("i", range(len(CFGS)))
def test_two_gloo_ranks_select_what_one_process_selects(i):
    out = torch.zeros(2, len(CFGS), len(BOX), dtype=torch.uint8).share_memory_()
    mp.spawn(_worker, args=(_free_port(), out), nprocs=2, join=True)
    got = torch.cat([out[0, i, :SPLIT], out[1, i, SPLIT:]]).bool()
    cfg = CFGS[i]
    ref = select_over_batch({"box": BOX, "cls": CLS}, VALID, 0.3, cfg, _groups(cfg))
    assert got.tolist() == ref.tolist()
    # ... and differs from ranking each rank's share alone (what the result would be without the gather)
    a, b = slice(None, SPLIT), slice(SPLIT, None)
    alone = torch.cat([select_over_batch({"box": BOX[a], "cls": CLS[a]}, VALID[a], 0.3, cfg, _groups(cfg, a)),
                       select_over_batch({"box": BOX[b], "cls": CLS[b]}, VALID[b], 0.3, cfg, _groups(cfg, b))])
    assert alone.tolist() != ref.tolist()


def _share_worker(rank, port, out):
    from yolov5_coteach.distributed import from_rank0

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    mine = {"img0.jpg": (torch.tensor([[1.0, 0.5, 0.5, 0.2, 0.1]]), torch.tensor([3]))} if rank == 0 else {"x": 0}
    got = from_rank0(mine)
    rows, src = got["img0.jpg"]
    out[rank] = torch.cat([rows.view(-1), src.float(), torch.tensor([float(len(got))])])
    dist.barrier()
    dist.destroy_process_group()


def test_from_rank0_gives_every_rank_what_rank0_holds():
    # the in-run refinement: rank 0 reviews, every rank trains on its refined labels (rank 1's own value is ignored)
    from yolov5_coteach.distributed import from_rank0

    assert from_rank0([1, 2]) == [1, 2]  # no process group: the identity
    out = torch.zeros(2, 7).share_memory_()
    mp.spawn(_share_worker, args=(_free_port(), out), nprocs=2, join=True)
    assert torch.equal(out, torch.tensor([[1.0, 0.5, 0.5, 0.2, 0.1, 3.0, 1.0]] * 2))
