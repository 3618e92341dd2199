"""Selection memory (issue 12, beyond the paper): rank each box by its peer's readings over the run, not one batch.

The paper ranks a box on the loss its peer gives it in the current mini-batch. Over a long run the peer learns to
fit labels it once rightly doubted (on the demo at 100 epochs the per-object pair falls under plain training), and a
single augmented view is a noisy reading anyway. With a memory, every train box keeps a running mean of the scores
its peer gave it, each time the box was in a mini-batch (the class-centred score the selection ranks), and the
mini-batch is ranked on those means. A box the peer found unusually costly early keeps that doubt after the peer has
memorised it; a clean box that one crop made hard is not dropped for it. It is the frozen judges' idea
(``select_judges``) without an epoch to choose: the mean over all readings weights the whole run alike.

``decay`` (β) sets the memory: each reading ``s`` moves the mean ``m`` by ``(s − m) · max(1 − β, 1 / n)`` where
``n`` counts the box's readings so far: β = 1 is the plain mean over all of them, β < 1 the plain mean until
``n = 1 / (1 − β)`` and then an exponential moving average over about that many readings.

Boxes are told apart by a *box id*: its row in the train set's labels (``ignore_regions.IgnoreRegionDataset`` carries
it through the augmentations as a last class column; the trainer moves it to ``batch["box_id"]``). Rows with id −1
(mined boxes, rows of an image added by mixup from a dataset without ids) are ranked on their current score.
"""

from __future__ import annotations

import numpy as np
import torch


def update_running_mean(mean: torch.Tensor, count: torch.Tensor, ids: torch.Tensor, values: torch.Tensor,
                        decay: float = 1.0) -> torch.Tensor:
    """Fold one mini-batch's readings into the per-box running means (in place) and return each reading's mean.

    Several readings of one box in the same mini-batch (the same image in two mosaics) count as one reading, their
    mean. Entries with ``id < 0`` or a non-finite value change nothing and get their own value back.

    Args:
        mean (torch.Tensor): (N,) float, running mean per box id.
        count (torch.Tensor): (N,) long, readings per box id so far.
        ids (torch.Tensor): (n,) long box ids of the readings (−1: no id).
        values (torch.Tensor): (n,) this mini-batch's scores.
        decay (float): β in (0, 1]; 1 is the mean over every reading.

    Returns:
        (torch.Tensor): (n,) the updated mean of each reading's box (its own value where it has no id).

    Examples:
        >>> mean, count = torch.zeros(3), torch.zeros(3, dtype=torch.long)
        >>> update_running_mean(mean, count, torch.tensor([0, 2]), torch.tensor([1.0, 4.0])).tolist()
        [1.0, 4.0]
        >>> update_running_mean(mean, count, torch.tensor([0, 0, -1]), torch.tensor([2.0, 4.0, 9.0])).tolist()
        [2.0, 2.0, 9.0]
        >>> count.tolist()
        [2, 0, 1]
    """
    if not 0.0 < decay <= 1.0:
        raise ValueError(f"memory decay must be in (0, 1], got {decay}")
    out = values.detach().float().clone()
    ok = (ids >= 0) & torch.isfinite(out)
    if not ok.any():
        return out
    idx = ids[ok].long().to(mean.device)
    uniq, inv = torch.unique(idx, return_inverse=True)
    batch_sum = torch.zeros(len(uniq), dtype=mean.dtype, device=mean.device).index_add_(0, inv, out[ok].to(mean))
    batch_n = torch.zeros(len(uniq), dtype=mean.dtype, device=mean.device).index_add_(0, inv, torch.ones_like(
        inv, dtype=mean.dtype))
    reading = batch_sum / batch_n
    n = count[uniq] + 1
    step = torch.clamp(1.0 / n.to(mean.dtype), min=1.0 - float(decay))
    mean[uniq] = mean[uniq] + (reading - mean[uniq]) * step
    count[uniq] = n
    out[ok] = mean[uniq][inv].to(out)
    return out


class SelectionMemory:
    """Running means of one peer's selection scores per train box (module docstring); grows with the largest id.

    Examples:
        >>> mem = SelectionMemory(decay=1.0)
        >>> mem.update(torch.tensor([4]), torch.tensor([3.0])).tolist(), len(mem)
        ([3.0], 5)
        >>> mem.update(torch.tensor([4]), torch.tensor([1.0])).tolist()
        [2.0]
    """

    def __init__(self, decay: float = 1.0):
        """An empty memory with decay β."""
        if not 0.0 < float(decay) <= 1.0:
            raise ValueError(f"select_memory (the memory's decay β) must be in (0, 1], got {decay}")
        self.decay = float(decay)
        self.mean = torch.zeros(0)
        self.count = torch.zeros(0, dtype=torch.long)

    def __len__(self) -> int:
        """Box ids the memory has room for."""
        return len(self.mean)

    def _grow(self, size: int, device) -> None:
        if self.mean.device != torch.device(device):
            self.mean, self.count = self.mean.to(device), self.count.to(device)
        if size > len(self.mean):
            extra = size - len(self.mean)
            self.mean = torch.cat([self.mean, torch.zeros(extra, device=device)])
            self.count = torch.cat([self.count, torch.zeros(extra, dtype=torch.long, device=device)])

    def update(self, ids: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """Fold in one mini-batch's readings; each reading's running mean (``update_running_mean``)."""
        ids = ids.view(-1).long()
        if len(ids):
            self._grow(int(ids.max()) + 1, values.device)
        return update_running_mean(self.mean, self.count, ids.to(values.device), values.view(-1), self.decay)

    def state_dict(self) -> dict:
        """What ``last.pt`` keeps for resume."""
        return {"decay": self.decay, "mean": self.mean.cpu(), "count": self.count.cpu()}

    def load_state_dict(self, state: dict) -> None:
        """Restore from ``state_dict`` (the decay stays as configured)."""
        self.mean, self.count = state["mean"].float().clone(), state["count"].long().clone()


def remembered_majority(memory: SelectionMemory, ids: torch.Tensor, named: torch.Tensor,
                        rows: torch.Tensor) -> torch.Tensor:
    """``extent_memory``: fold this mini-batch's readings of a yes/no verdict per object into ``memory`` and return,
    per object, the verdict where it also held in at least half of the box's readings so far (this one included).

    Only objects with a positive (``rows``, each positive's object) are read: one without is not seen by the
    models, so its verdict (False) is not a reading. Objects without an id (−1: mined boxes) keep this batch's verdict.

    Args:
        memory (SelectionMemory): Running means of the verdict per box id.
        ids (torch.Tensor): (n,) the objects' box ids.
        named (torch.Tensor): (n,) bool, this batch's verdict per object.
        rows (torch.Tensor): (n_pos,) the object of each positive.

    Returns:
        (torch.Tensor): (n,) bool.

    Examples:
        >>> mem = SelectionMemory(1.0)
        >>> yes, no, rows = torch.tensor([True, True]), torch.tensor([False, False]), torch.tensor([0, 1])
        >>> remembered_majority(mem, torch.tensor([0, 1]), no, rows).tolist()
        [False, False]
        >>> remembered_majority(mem, torch.tensor([0, 1]), yes, torch.tensor([0])).tolist()  # 1 of 2; object 1 unseen
        [True, False]
        >>> remembered_majority(mem, torch.tensor([0, -1]), yes, rows).tolist(), mem.count.tolist()
        ([True, True], [3, 1])
    """
    named = named.bool()
    seen = torch.zeros(len(named), dtype=torch.bool, device=named.device)
    seen[rows.long().to(named.device)] = True
    read = seen.nonzero().view(-1)
    if len(read) == 0:
        return named & seen
    share = memory.update(ids.view(-1).long().to(named.device)[read], named[read].float())
    out = torch.zeros_like(named)
    out[read] = named[read] & (share.to(named.device) >= 0.5)
    return out


def remembered_scores(mean: np.ndarray, count: np.ndarray, starts: dict, im_file: str, n: int) -> np.ndarray:
    """The running means for the ``n`` label rows of one train image, in label order (what the probe and the review
    queue rank when ``select_memory`` is on), from a memory's ``mean`` / ``count`` as arrays (``trainer_memory``); NaN
    for a box never read, or an image without ids.

    Examples:
        >>> remembered_scores(np.array([0.0, 0.0, 0.0, 2.0]), np.array([0, 0, 0, 1]), {"a.jpg": 2}, "a.jpg", 3).tolist()
        [nan, 2.0, nan]
    """
    out = np.full(n, np.nan)
    start = starts.get(im_file)
    if start is None or n == 0:
        return out
    ids = np.arange(start, start + n)
    have = ids < len(mean)
    idx = ids[have]
    out[have] = np.where(count[idx] > 0, mean[idx], np.nan)
    return out


def trainer_memory(trainer):
    """``(memories, starts)`` of a run with ``select_memory`` — ``{"f", "g"}``: each live memory's ``(mean, count)``
    as numpy arrays, taken once per pass, and the train dataset's first box id per image — or None (off, or no train
    loader). Before the criterion is built, a resumed run's saved memories (``pair.memory_state``), so the first
    resumed epoch's forget-rate cap reads what the interrupted run had read."""
    model = getattr(trainer, "model", None)
    crit = getattr(model, "criterion", None)
    ds = getattr(getattr(trainer, "train_loader", None), "dataset", None)
    starts = getattr(ds, "box_id_start", None)
    if starts is None:
        return None
    if crit is None and getattr(model, "memory_state", None) is not None:
        return {k: (st["mean"].float().cpu().numpy(), st["count"].long().cpu().numpy())
                for k, st in model.memory_state.items()}, starts
    if crit is None or getattr(crit, "memory", None) is None:
        return None
    return {k: (m.mean.cpu().numpy(), m.count.cpu().numpy()) for k, m in crit.memory.items()}, starts


def split_box_ids(batch: dict) -> dict:
    """Move the last ``cls`` column of a collated batch (the box ids, ``IgnoreRegionDataset.enable_box_ids``) into
    ``batch["box_id"]`` (N,) long; ``cls`` keeps its other columns. Call after the ignore rows left the batch.

    Examples:
        >>> b = split_box_ids({"cls": torch.tensor([[2.0, 7.0], [0.0, -1.0]])})
        >>> b["cls"].tolist(), b["box_id"].tolist()
        ([[2.0], [0.0]], [7, -1])
    """
    cls = batch["cls"]
    if cls.ndim != 2 or cls.shape[1] < 2:
        raise ValueError(f"select_memory: the batch's cls has no box-id column (shape {tuple(cls.shape)})")
    batch["box_id"] = cls[:, -1].round().long()
    batch["cls"] = cls[:, :-1]
    return batch


__all__ = ["SelectionMemory", "remembered_scores", "split_box_ids", "trainer_memory", "update_running_mean"]
