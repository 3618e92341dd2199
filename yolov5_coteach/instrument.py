"""Noise probe: how well does the peer's small-loss ranking find the boxes that are truly noisy?

When the train labels were made by the noise injector (``noise.json``: a tag per label line — ``clean``,
``loose``, ``wrong``, ``loose+wrong``, ``halluc``), each epoch the probe scores every train box without
augmentation: for model f, the score its peer g gives the box (each ``l_sel`` term reduced over f's anchors of the
box, then combined, exactly as training scores objects), and vice versa. At the target rate r̂ it "drops" the
highest-scoring share — as the selection ranks them: divided by each class's median under ``select_balance=median``,
per class under ``class`` (per class and size stratum with ``size_strata``), and only where both models' readings
drop a box under ``drop_rule=both`` (``review.drop_verdicts``), and with ``select_judges=max`` on the larger of the
peer's and the peer's frozen judge's class-centred ranks (``review.judged_scores``), once the judges exist; with
``select_memory`` on the running means of the peer's training scores per box (``memory.py``) instead of this pass's
scores — and reports, per model:

- ``precision``: of the dropped boxes, the share truly noisy; ``recall``: of the noisy boxes, the share dropped;
- ``recall_<type>``: the share of each noise type dropped; ``auroc``: P(a noisy box outranks a clean one);
- ``auroc_<other signal>``: the same AUROC with the other selection signal (``hard`` vs ``weighted``).

With the mined pool (``mine_pool``) it also reads the pool's boxes against the injector's record of the removed
objects: ``pool_boxes`` (how many), ``pool_precision`` (the share that are a missed object: same class, IoU ≥ 0.5)
and ``pool_recall`` (the share of the missed objects pooled), from ``pool_quality``.

Columns ``noise/...`` appear in ``results.csv``. Ranking is global over the train set (training ranks within each
mini-batch; the two agree in expectation).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .compat import global_rng_kept, train_split_loader
from .criterion import object_scores
from .memory import remembered_scores, trainer_memory
from .selection import center_per_group

TYPES = ("loose", "wrong", "halluc", "background")


def is_noisy(tag: str) -> bool:
    """Any tag but ``clean`` is noise."""
    return tag != "clean"


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a random positive > score of a random negative), ties counting 1/2 (Mann-Whitney U).

    Examples:
        >>> auroc(np.array([0.9, 0.2, 0.5, 0.1]), np.array([True, False, True, False]))
        1.0
    """
    scores, positive = np.asarray(scores, float), np.asarray(positive, bool)
    n_pos, n_neg = positive.sum(), (~positive).sum()
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = scores.argsort(kind="mergesort")
    ranks = np.empty(len(scores))
    s = scores[order]
    i = 0
    while i < len(s):  # average ranks over ties
        j = i
        while j + 1 < len(s) and s[j + 1] == s[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def selection_quality(loss: np.ndarray, tags: list[str], rate: float,
                      dropped: np.ndarray | None = None) -> dict[str, float]:
    """Quality of dropping the ``rate`` share of highest-loss boxes, against the true noise tags.

    Args:
        loss: (N,) the peer's loss per box (NaN: the box had no positive anchor and cannot be ranked).
        tags: N noise tags.
        rate: Share of rankable boxes dropped.
        dropped: (N,) bool, the boxes the selection drops, when it is not the plain top ``rate`` share of ``loss``
            (e.g. ``review.drop_verdicts`` under a class-aware ranking or ``drop_rule=both``).

    Returns:
        (dict): precision, recall, recall per noise type, auroc.

    Examples:
        >>> q = selection_quality(np.array([0.1, 0.9, 0.8, 0.2]), ["clean", "halluc", "clean", "loose"], 0.5)
        >>> q["precision"], q["recall"], q["recall_halluc"], q["recall_loose"]
        (0.5, 0.5, 1.0, 0.0)
    """
    loss = np.asarray(loss, float)
    noisy = np.array([is_noisy(t) for t in tags])
    ok = ~np.isnan(loss)
    k = int(round(rate * ok.sum())) if dropped is None else 0
    dropped = np.zeros(len(loss), bool) if dropped is None else np.asarray(dropped, bool)
    if k:
        idx = np.flatnonzero(ok)
        dropped[idx[np.argsort(-loss[idx], kind="mergesort")[:k]]] = True
    out = {
        "precision": float((dropped & noisy).sum() / max(dropped.sum(), 1)),
        "recall": float((dropped & noisy).sum() / max(noisy.sum(), 1)),
        "auroc": auroc(loss[ok], noisy[ok]),
    }
    for t in TYPES:
        m = np.array([t in tag.split("+") for tag in tags])
        out[f"recall_{t}"] = float((dropped & m).sum() / max(m.sum(), 1))
    return out


def pool_quality(pool: dict[str, np.ndarray], missed: dict[str, list], iou: float = 0.5) -> dict[str, float]:
    """How much of the mined pool is real: ``pool``: image stem → (q, 5) class + normalised cx cy w h (the pooled
    boxes); ``missed``: image stem → the injector's removed objects, ``[cls, cx, cy, w, h]`` each. A pooled box is a
    hit where an unused missed object of its class overlaps it by at least ``iou`` (one object per box).

    Examples:
        >>> pool = {"a": np.array([[0.0, 0.5, 0.5, 0.2, 0.2], [1.0, 0.1, 0.1, 0.1, 0.1]])}
        >>> pool_quality(pool, {"a": [[0, 0.5, 0.52, 0.2, 0.2]], "b": [[2, 0.3, 0.3, 0.1, 0.1]]})
        {'pool_boxes': 2.0, 'pool_precision': 0.5, 'pool_recall': 0.5}
    """
    from torchvision.ops import box_iou

    from .compat import xywh2xyxy

    n_missed = sum(len(v) for v in missed.values())
    n, hits = 0, 0
    for stem, rows in pool.items():
        rows = np.asarray(rows, np.float32).reshape(-1, 5)
        n += len(rows)
        m = np.asarray(missed.get(stem, []), np.float32).reshape(-1, 5)
        if not len(rows) or not len(m):
            continue
        ov = box_iou(xywh2xyxy(torch.from_numpy(rows[:, 1:])), xywh2xyxy(torch.from_numpy(m[:, 1:])))
        ov[torch.from_numpy(rows[:, :1]) != torch.from_numpy(m[:, 0])[None]] = 0.0
        used = torch.zeros(len(m), dtype=torch.bool)
        for i in range(len(rows)):
            r = ov[i].masked_fill(used, 0.0)
            j = int(r.argmax())
            if float(r[j]) >= iou:
                used[j] = True
                hits += 1
    return {"pool_boxes": float(n), "pool_precision": hits / n if n else 0.0,
            "pool_recall": hits / n_missed if n_missed else 0.0}


def find_noise_log(train_path: str | Path) -> Path | None:
    """``noise.json`` of a dataset made by the injector: next to ``images/`` of the train split, if any."""
    p = Path(train_path)
    for cand in (p.parent.parent / "noise.json", p.parent / "noise.json", p / "noise.json"):
        if cand.is_file():
            return cand
    return None


class NoiseProbe:
    """Scores all train boxes with both EMA models each epoch and compares the ranking with ``noise.json``."""

    def __init__(self, trainer, noise_log: Path):
        """Load the tags and build an augmentation-free loader over the train images."""
        images = json.loads(Path(noise_log).read_text())["images"]
        self.tags = {k: v["tags"] for k, v in images.items()}
        self.missed = {k: v.get("missed", []) for k, v in images.items()}  # the removed objects (mined pool's truth)
        self.loader = train_split_loader(trainer)
        self.skipped = 0

    @torch.no_grad()
    @global_rng_kept()  # a pass the plain trainer does not make: the augmentation stream stays as it was
    def __call__(self, trainer, rate: float) -> dict[str, float]:
        """Return the ``noise/...`` metrics for both models at rate ``rate``."""
        pair = trainer.ema.ema
        crit = trainer.model.criterion  # families built on the live models; only their settings are used here
        if crit is None:
            return {}
        models = {"f": pair.model_f, "g": pair.model_g}
        from .compat import unwrap_model

        judges = getattr(unwrap_model(trainer.model), "judges", None) if crit.cfg.select_judges != "none" else None
        judged = {"f": [], "g": []}  # select_judges: the peer's frozen judge's scores, ranked with the peer's
        memory = trainer_memory(trainer)  # select_memory: the selection ranks the peer's running means
        remembered = {"f": [], "g": []}
        losses = {"f": [], "g": []}
        other = "weighted" if crit.cfg.select_signal == "hard" else "hard"
        losses_other = {"f": [], "g": []}  # the other signal, for its AUROC only (ablation for free)
        tags, classes = [], []
        for batch in self.loader:
            batch = trainer.preprocess_batch(batch)
            preds = {r: m(batch["img"]) for r, m in models.items()}
            dec = {r: crit.loss_f.decode(preds[r]) for r in models}
            if judges is not None:
                dec_j = {r: crit.loss_f.decode(j(batch["img"])) for r, j in zip(("f", "g"), judges)}
            n_t = int(batch["cls"].shape[0])
            bidx = batch["batch_idx"].long().tolist()
            per_img = {}
            for row, b in enumerate(bidx):
                per_img.setdefault(b, []).append(row)
            valid_rows = []
            for b, rows in per_img.items():
                stem = Path(batch["im_file"][b]).stem
                t = self.tags.get(stem)
                if t is None or len(t) != len(rows):
                    self.skipped += 1
                    continue
                valid_rows += rows
                tags += t
                if memory is not None:
                    for r in ("f", "g"):
                        remembered[r].append(remembered_scores(*memory[0][r], memory[1], batch["im_file"][b], len(rows)))
            classes.append(crit.selection_groups(batch).view(-1).long().cpu().numpy()[valid_rows])  # size_strata
            for me, peer in (("f", "g"), ("g", "f")):
                a = crit.loss_f.assign(dec[me], batch)
                for sig, store in ((crit.cfg.select_signal, losses), (other, losses_other)):
                    if sig not in getattr(crit.loss_f, "signals", ("hard", "weighted")):
                        continue  # e.g. the anchor head has only the paper's terms
                    terms = crit.loss_f.selection_terms(dec[peer], a, batch, sig)
                    obj, has = object_scores(terms, a, crit.cfg)
                    obj = torch.where(has, obj, torch.full_like(obj, float("nan")))
                    store[me].append(obj.cpu().numpy()[valid_rows])
                if judges is not None:
                    terms = crit.loss_f.selection_terms(dec_j[peer], a, batch, crit.cfg.select_signal)
                    obj, has = object_scores(terms, a, crit.cfg)
                    obj = torch.where(has, obj, torch.full_like(obj, float("nan")))
                    judged[me].append(obj.cpu().numpy()[valid_rows])
        from .review import drop_verdicts, judged_scores

        cfg = crit.cfg
        cls = np.concatenate(classes) if classes else np.zeros(0, int)
        scores = {r: np.concatenate(losses[r]) if losses[r] else np.zeros(0) for r in ("f", "g")}
        balance = cfg.select_balance
        if memory is not None:  # the running means (already class-centred under median) replace this pass's scores
            scores = {r: np.concatenate(remembered[r]) if remembered[r] else np.zeros(0) for r in ("f", "g")}
            balance = "none" if balance == "median" else balance
        if judges is not None:  # as the judged selection ranks them: each ranker centred, the worse verdict counts
            for r in ("f", "g"):
                scores[r], b = judged_scores(scores[r], np.concatenate(judged[r]), cls, cfg.select_balance)
            balance = b
        dropped = {r: drop_verdicts(scores[r], cls, rate, balance) for r in ("f", "g")}
        if cfg.drop_rule == "both" and cfg.coteach_mode == "per-object":
            dropped["f"] = dropped["g"] = dropped["f"] & dropped["g"]
        out = {}
        for r in ("f", "g"):
            ranked = scores[r]  # the AUROC of the scores as the selection ranks them
            if balance == "median" and len(ranked):
                ranked = center_per_group(torch.from_numpy(ranked), groups=torch.from_numpy(cls),
                                          min_count=1).double().numpy()
            q = selection_quality(ranked, tags, rate, dropped[r])
            out.update({f"noise/{k}_{r}": round(v, 5) for k, v in q.items()})
            lo = np.concatenate(losses_other[r]) if losses_other[r] else np.zeros(0)
            ok = ~np.isnan(lo)
            out[f"noise/auroc_{other}_{r}"] = round(auroc(lo[ok], np.array([is_noisy(t) for t in tags])[ok]), 5)
        if cfg.mine_pool is not None:  # the pool this epoch trained on (refreshed at its start)
            pool = getattr(trainer.train_loader.dataset, "mined_pool", {})
            q = pool_quality({Path(f).stem: v for f, v in pool.items()}, self.missed)
            out.update({f"noise/{k}": round(v, 5) for k, v in q.items()})
        return out
