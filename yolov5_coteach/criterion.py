"""The co-teaching criterion: two models' losses, each masked by its peer's small-loss selection.

Framework-free apart from the loss families (``loss.py``): it only calls ``decode``, ``assign``,
``selection_terms`` and ``masked_loss``.
"""

from __future__ import annotations

import torch

from .class_rates import BINS, KNOWN_RAMP, add_readings, detectability_scales
from .compat import xywh2xyxy
from .config import BOX_TERMS, CLASS_TERMS, CoTeachConfig
from .correction import (
    agreed_other_class,
    agreement_weights,
    best_positive_boxes,
    blend,
    confirmed_extents,
    corrected_classes,
    corrected_targets,
    dropped_objects,
    object_boxes,
    object_class_max,
    rebox_dropped,
    relabel_dropped,
)
from .distributed import gather_candidates, world_size
from .memory import SelectionMemory, remembered_majority
from .mining import mine_batch
from .selection import (
    aggregate_terms,
    candidate_scores,
    center_per_group,
    combine_terms,
    keep_unless_both_drop,
    normalized_rank,
    scale_drops,
    strata_groups,
    select_small_loss_per_group,
)


def object_scores(terms: dict[str, torch.Tensor], a, cfg: CoTeachConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """One score per ground-truth object of the batch from the peer's per-positive terms (``cfg`` decides how)."""
    return candidate_scores(terms, cfg.weights, a.fg_rows, a.n_targets, cfg.object_reduce, cfg.select_combine)


def select_over_batch(per_term: dict[str, torch.Tensor], valid: torch.Tensor, rate: float, cfg: CoTeachConfig,
                      groups: torch.Tensor | None = None, judge_term: dict[str, torch.Tensor] | None = None,
                      ids: torch.Tensor | None = None, memory: SelectionMemory | None = None,
                      drop_scales: tuple[torch.Tensor, torch.Tensor] | None = None):
    """Keep mask of this process's candidates, ranked among the whole mini-batch's (all DDP ranks' candidates).

    Args:
        per_term (dict[str, torch.Tensor]): The peer's terms per candidate (``selection.aggregate_terms``), each (n,).
        valid (torch.Tensor): (n,) bool, candidates with at least one positive.
        rate (float): Forget rate r_e.
        cfg (CoTeachConfig): ``weights`` and ``select_combine``.
        groups (torch.Tensor, optional): (n,) the candidates' labelled classes: each class is ranked apart
            (``select_balance=class``) or its scores divided by the class's median before one ranking
            (``select_balance=median``); None ranks them all together.
        judge_term (dict[str, torch.Tensor], optional): A frozen judge's terms on the same candidates
            (``select_judges=max``): the peer's and the judge's scores are each divided by their (class's) median
            and ranked in the batch, and a candidate is ranked by the larger rank, so what either finds unusually
            costly goes. Ranks, not the centred scores: an early judge's scores spread far less than the live
            peer's (on the demo a judge of epoch 10 gives nearly every box ≈ 0.9), so its doubts would never reach
            the top of a ranking on the scores themselves.
        ids (torch.Tensor, optional): (n,) the candidates' box ids (−1: none), with ``memory``
            (``select_memory``): the peer's score that would be ranked (class-centred under ``median``) is folded
            into the box's running mean, and the mean is ranked instead (``memory.py``).
        memory (SelectionMemory, optional): The peer's memory of its scores per box.
        drop_scales (tuple, optional): ``(classes, scales)``, the candidates' (n,) labelled classes and the (C,) share
            of its drops each class keeps (``class_rates``; ``selection.scale_drops`` on the whole batch's ranking).

    Returns:
        (torch.Tensor): (n,) bool, the candidates to train on.
    """
    names = list(per_term)
    jnames = list(judge_term or {})
    remembered = memory is not None and ids is not None
    cols = ([per_term[t] for t in names] + [judge_term[t] for t in jnames]
            + ([ids.to(valid.device)] if remembered else [])
            + ([drop_scales[0].to(valid.device)] if drop_scales is not None else [])
            + ([groups.to(valid.device)] if groups is not None else []))
    values, valid_all, mine = gather_candidates(torch.stack([c.float() for c in cols], 1), valid)
    score = combine_terms({t: values[:, i] for i, t in enumerate(names)}, cfg.weights, valid_all, cfg.select_combine)
    g = values[:, -1].long() if groups is not None else None
    if remembered:  # every rank folds in the same gathered readings, so the memories stay equal across DDP ranks
        box = values[:, len(names) + len(jnames)].round().long()
        box = torch.where(valid_all, box, torch.full_like(box, -1))

        def recall(s):
            return memory.update(box, s)
    else:
        def recall(s):
            return s
    if jnames:  # two rankers: each centred on its (class) median and ranked, the worse rank counts
        judged = combine_terms({t: values[:, len(names) + i] for i, t in enumerate(jnames)}, cfg.weights, valid_all,
                               cfg.select_combine)
        score = torch.maximum(normalized_rank(recall(center_per_group(score, valid_all, g)), valid_all),
                              normalized_rank(center_per_group(judged, valid_all, g), valid_all))
        if cfg.select_balance == "median":
            g = None
    elif cfg.select_balance == "median" and g is not None:  # one overall median cannot change the ranking
        score, g = recall(center_per_group(score, valid_all, g)), None
    else:
        score = recall(score)
    keep = select_small_loss_per_group(score, rate, valid=valid_all, groups=g)
    if drop_scales is not None:
        labels = values[:, len(names) + len(jnames) + int(remembered)].round().long()
        keep = scale_drops(keep, score, valid_all, labels, drop_scales[1].to(keep.device))
    return keep[mine]


def _check_terms(terms, cfg):
    for t in cfg.terms:
        if t not in terms:
            raise ValueError(f"select_loss term '{t}' is not available for this head (has {sorted(terms)})")


class CoTeachCriterion:
    """Loss of a model pair under co-teaching (the paper's Algorithm 1, per mini-batch).

    Each model is trained only on the positives (anchors, objects or images) that its *peer* ranks lowest by
    ``l_sel``; the peer scores this model's own positives against this model's own targets, so the judgement is
    defined even though the anchor-free assigner gives each model different positives.

    Args:
        loss_f, loss_g: Loss families of the two models (``loss.AnchorFreeLoss``); ``loss_g`` None in mode ``none``.
        cfg (CoTeachConfig): Co-teaching settings.

    Attributes:
        rate (float): Current forget rate r_e, set by the trainer at each epoch start.
    """

    def __init__(self, loss_f, loss_g, cfg: CoTeachConfig):
        """Store both loss families and the settings."""
        if loss_g is not None and cfg.terms and "obj" in cfg.terms and not loss_f.has_objectness:
            raise ValueError("select_loss term 'obj' needs a head with objectness; this head has none")
        self.loss_f, self.loss_g, self.cfg = loss_f, loss_g, cfg
        for fam in (loss_f, loss_g):  # missed objects: the families' positive targets (missing.py)
            if fam is not None:
                fam.miss_rate = cfg.miss_rate
        self.rate = 0.0
        self.mined = 0  # boxes added by mining (mine_conf) since the trainer last reset it (each epoch)
        self.relabelled = 0  # dropped boxes kept under another class (relabel_conf), counted like ``mined``
        self.reboxed = 0  # dropped boxes kept on the pair's box (rebox_conf), likewise
        self.extents_kept = 0  # dropped boxes whose box terms are kept (extent_iou), likewise
        self.class_corrected = 0  # class correction: box targets moved to another class (both models), likewise
        self.moved_share = 0.0  # box correction: share of the last side's objects moved in the last batch
        self.moved_sum, self.moved_n = 0.0, 0  # ... and the sum of the batches' shares and their count (each epoch)
        # select_memory: the peer's running scores per train box; "f": g's readings, which select f's boxes
        self.memory = ({side: SelectionMemory(cfg.select_memory) for side in ("f", "g")}
                       if cfg.select_memory is not None and loss_g is not None and cfg.coteach_mode == "per-object"
                       else None)
        # extent_memory: each side's running share of readings in which the pair named another class for a box
        self.extent_memory = ({side: SelectionMemory(cfg.extent_memory) for side in ("f", "g")}
                              if cfg.extent_memory is not None and loss_g is not None
                              and cfg.coteach_mode == "per-object" else None)
        self.size_edges = None  # size_strata: the train labels' size edges, set by the trainer (selection.size_edges)
        # class_rates: this epoch's readings of the pair's confidence per labelled class, and the scales in use
        self.class_hist = (torch.zeros(int(loss_f.nc), BINS)
                           if cfg.class_rates != "none" and loss_g is not None and cfg.coteach_mode == "per-object"
                           else None)
        self.class_scales = None  # (C,) set by update_class_scales at each epoch start; None: every class 1
        names = tuple(loss_f.loss_names)
        self.loss_names = names + (tuple(f"g_{n}" for n in names) + ("keep_f", "keep_g") if loss_g else ())

    def selection_groups(self, batch: dict) -> torch.Tensor | None:
        """Each target row's group for the balanced ranking: ``batch["cls"]`` as it is, or with ``size_strata`` its
        class crossed with its size stratum (``selection.strata_groups`` at the trainer's ``size_edges``)."""
        classes = batch.get("cls")
        if classes is None or self.size_edges is None or self.cfg.size_strata <= 1:
            return classes
        classes = _box_classes(classes, batch["bboxes"].device)
        return strata_groups(classes, batch["bboxes"][:, 2:4], self.size_edges)

    def keep_masks(self, peer_terms: dict[str, torch.Tensor], a, classes: torch.Tensor | None = None,
                   judge_terms: dict[str, torch.Tensor] | None = None, ids: torch.Tensor | None = None,
                   memory: SelectionMemory | None = None, labels: torch.Tensor | None = None):
        """Turn the peer's per-positive selection terms into keep / ignore masks over this model's anchors.

        Args:
            peer_terms (dict[str, torch.Tensor]): The peer's l_sel terms at this model's positives, each (M,).
            a (Assignment): This model's assignment.
            classes (torch.Tensor, optional): (n_targets,) the batch's labelled classes; with
                ``select_balance=class`` each class's candidates are ranked apart (required then), with ``median`` each
                class's scores are centred on its median (without them: one class, the paper's ranking).
            judge_terms: The frozen judge's terms at the same positives (``select_judges``), or None.
            ids, memory: The batch's (n_targets,) box ids and the peer's ``SelectionMemory`` (``select_memory``).
            labels (torch.Tensor, optional): (n_targets,) the labelled classes, for ``class_rates`` (once its scales
                are set); ``classes`` may be class × size stratum.

        Returns:
            keep (torch.Tensor): (B, A) bool, positives to train on (with ``drop_terms=split``: their box terms).
            ignore (torch.Tensor | None): (B, A) bool, anchors removed from the classification term.
            keep_cls (torch.Tensor | None): With ``drop_terms=split``, the positives whose class (and objectness)
                terms are trained, selected on the class terms of l_sel alone; None otherwise (= ``keep``).
        """
        cfg, fg = self.cfg, a.fg
        if cfg.coteach_mode == "per-image":  # standard co-teaching: an image's score is the mean over its positives
            keep = torch.zeros_like(fg)
            per_term, has = aggregate_terms(peer_terms, cfg.weights, a.fg_images, a.n_images, "mean")
            keep_img = select_over_batch(per_term, has, self.rate, cfg) | ~has  # images without positives kept
            keep[fg] = keep_img[a.fg_images]
            return keep, a.expand_images(~keep_img), None  # a dropped image is removed from the loss entirely
        keeps, has, spread = self.candidate_keeps(peer_terms, a, classes, judge_terms, ids, memory, labels)
        return _spread_keeps(keeps, spread, fg)

    def candidate_keeps(self, peer_terms: dict[str, torch.Tensor], a, classes: torch.Tensor | None = None,
                        judge_terms: dict[str, torch.Tensor] | None = None, ids: torch.Tensor | None = None,
                        memory: SelectionMemory | None = None, labels: torch.Tensor | None = None):
        """The peer's verdict per candidate in per-object mode, before it is spread over this model's anchors.

        Returns:
            keeps (dict[str, torch.Tensor]): ``{"all": keep}``, or with ``drop_terms=split`` ``{"box": …, "cls": …}``;
                each (n,) bool over the candidates (objects: target rows; anchors: this model's positives).
            has (torch.Tensor): (n,) bool, the candidates the peer could rank (with at least one positive).
            spread: Index from this model's positives to their candidate (``a.fg_rows`` for objects).
        """
        cfg, fg = self.cfg, a.fg
        _check_terms(peer_terms, cfg)
        groups = None
        # without the batch's classes, median centring is over one class: the paper's ranking
        balanced = cfg.select_balance == "class" or (cfg.select_balance == "median" and classes is not None)
        if balanced:
            if classes is None:
                raise ValueError(f"select_balance={cfg.select_balance} needs the batch's classes")
            classes = _box_classes(classes, fg.device)
        judged = None
        if cfg.select == "object":
            per_term, has = aggregate_terms(peer_terms, cfg.weights, a.fg_rows, a.n_targets, cfg.object_reduce)
            if judge_terms is not None:
                judged, _ = aggregate_terms(judge_terms, cfg.weights, a.fg_rows, a.n_targets, cfg.object_reduce)
            spread = a.fg_rows
            groups = classes if balanced else None
            cand_labels = labels
        else:
            per_term, has = aggregate_terms(peer_terms, cfg.weights)
            if judge_terms is not None:
                judged, _ = aggregate_terms(judge_terms, cfg.weights)
            spread = slice(None)
            groups = classes[a.fg_rows] if balanced else None
            cand_labels = None if labels is None else labels.to(fg.device)[a.fg_rows]
        scaled = None
        if self.class_scales is not None and cand_labels is not None:  # class_rates: each class keeps its share
            scaled = (cand_labels.long().to(fg.device), self.class_scales)
        if cfg.drop_terms == "all":
            if cfg.select != "object":
                ids = memory = None  # a memory is per train box (the config refuses it with anchor selection)
            keep = select_over_batch(per_term, has, self.rate, cfg, groups, judged, ids, memory, scaled)
            return {"all": keep}, has, spread
        keeps = {}
        for name, group in (("box", BOX_TERMS), ("cls", CLASS_TERMS)):
            sub = {t: v for t, v in per_term.items() if t in group}
            jsub = None if judged is None else {t: v for t, v in judged.items() if t in group}
            # a group with no selection term (e.g. select_loss=cls for the box group) is never dropped
            keeps[name] = (select_over_batch(sub, has, self.rate, cfg, groups, jsub, drop_scales=scaled) if sub
                           else torch.ones_like(has))
        return keeps, has, spread

    def joint_keep_masks(self, peer_on_f, a_f, peer_on_g, a_g, classes: torch.Tensor | None = None,
                         judge_on_f=None, judge_on_g=None, ids=None, labels=None):
        """``drop_rule=both``: each object is dropped for both models only when each model's ranking drops it.

        g's ranking of the objects (on f's positives) and f's (on g's positives) are joined per object
        (``selection.keep_unless_both_drop``), then spread over each model's own positives.
        """
        mem_f, mem_g = self.memories(ids)
        by_g, has_g, spread_f = self.candidate_keeps(peer_on_f, a_f, classes, judge_on_f, ids, mem_f, labels)
        by_f, has_f, spread_g = self.candidate_keeps(peer_on_g, a_g, classes, judge_on_g, ids, mem_g, labels)
        joint = {k: keep_unless_both_drop(by_g[k], has_g, by_f[k], has_f) for k in by_g}
        return _spread_keeps(joint, spread_f, a_f.fg), _spread_keeps(joint, spread_g, a_g.fg)

    def memories(self, ids: torch.Tensor | None):
        """``(f's, g's)`` selection memories (``select_memory``; each holds the *peer's* readings), or ``(None, None)``
        when off or when the batch has no box ids (a batch not from the train loader, e.g. a test's)."""
        if self.memory is None or ids is None:
            return None, None
        return self.memory["f"], self.memory["g"]

    def candidate_scores(self, peer_terms: dict[str, torch.Tensor], a, classes: torch.Tensor | None = None):
        """The peer's one score per candidate (object, anchor or image, as the selection ranks them), valid ones.

        With ``select_balance=median`` and the batch's ``classes``, each score is divided by its class's median in
        the batch (this process's part of it under DDP), as the selection ranks them (per-image mode: images have no
        class, scores as they are).
        """
        cfg = self.cfg
        groups = None
        if classes is not None and cfg.select_balance == "median" and cfg.coteach_mode != "per-image":
            classes = _box_classes(classes, a.fg.device)
            groups = classes if cfg.select == "object" else classes[a.fg_rows]
        if cfg.coteach_mode == "per-image":
            per_term, has = aggregate_terms(peer_terms, cfg.weights, a.fg_images, a.n_images, "mean")
        elif cfg.select == "object":
            per_term, has = aggregate_terms(peer_terms, cfg.weights, a.fg_rows, a.n_targets, cfg.object_reduce)
        else:
            per_term, has = aggregate_terms(peer_terms, cfg.weights)
        score = combine_terms(per_term, cfg.weights, has, cfg.select_combine)
        if groups is not None:
            score = center_per_group(score, has, groups)
        return score[has]

    def record_scores(self, peer_terms: dict[str, torch.Tensor], a, classes: torch.Tensor | None = None) -> None:
        """Keep this batch's candidate scores (as the selection ranks them) for the epoch's forget-rate cap."""
        _check_terms(peer_terms, self.cfg)
        if not hasattr(self, "_seen"):
            self._seen = []
        self._seen.append(self.candidate_scores(peer_terms, a, classes).detach().float().cpu())

    def pop_scores(self) -> torch.Tensor:
        """All candidate scores recorded since the last call (then forgotten)."""
        seen, self._seen = getattr(self, "_seen", []), []
        return torch.cat(seen) if seen else torch.zeros(0)

    def correct_boxes(self, batch: dict, *sides, judges=None) -> None:
        """Move each model's box targets toward its peer's boxes where the peer sees the object (``correction.py``);
        the strength ramps with the forget rate (``r_e / r̂``). ``judges``: the frozen judges' decoded predictions
        ``(d_jf, d_jg)`` for ``correct_gate="agree-frozen"`` (nothing moves before they exist)."""
        cfg = self.cfg
        ramp = min(1.0, self.rate / cfg.noise_rate) if cfg.noise_rate > 0 else 1.0
        label = xywh2xyxy(batch["bboxes"].float())
        strength = cfg.box_correct * ramp
        shares = []
        for fam, d, a, peer_fam, d_peer in sides:
            if cfg.correct_gate == "agree-frozen":  # both judges' boxes at this model's objects; the judges never learn
                if judges is None:
                    continue
                jf, _ = object_boxes(*self.loss_f.peer_boxes(judges[0], a, batch), a.fg_rows, a.n_targets)
                jg, _ = object_boxes(*self.loss_g.peer_boxes(judges[1], a, batch), a.fg_rows, a.n_targets)
                t = label.to(jf.device)
                w, moved = agreement_weights(t, jf, jg, strength, cfg.agree_margin, floor=cfg.agree_floor)
                new = blend(t, (jf + jg) / 2, w)
            else:
                new, moved = self._peer_corrected(batch, label, strength, fam, d, a, peer_fam, d_peer)
            fam.set_target_boxes(d, a, new, moved)
            shares.append(float(moved.float().mean()) if len(moved) else 0.0)
        self.moved_share = shares[-1] if shares else 0.0
        self.moved_sum += sum(shares) / max(len(shares), 1)
        self.moved_n += 1

    def _peer_corrected(self, batch, label, strength, fam, d, a, peer_fam, d_peer):
        """One model's box targets under the live gates (``conf``, ``agree``, ``agree-median``): toward its peer."""
        cfg = self.cfg
        pb, pc = peer_fam.peer_boxes(d_peer, a, batch)
        ob, oc = object_boxes(pb, pc, a.fg_rows, a.n_targets)
        t = label.to(ob.device)
        if cfg.correct_gate.startswith("agree"):  # the two models agree with each other more than with the label
            own, _ = object_boxes(*fam.peer_boxes(d, a, batch), a.fg_rows, a.n_targets)
            w, moved = agreement_weights(t, own, ob, strength, cfg.agree_margin,
                                         center=cfg.correct_gate == "agree-median", floor=cfg.agree_floor)
            return blend(t, ob, w), moved
        return corrected_targets(t, ob, oc, strength, cfg.correct_conf)

    @staticmethod
    def _class_maxes(side, cache: dict | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Each object's class probabilities at its best positive, by the model itself and by its peer
        (``correction.object_class_max``); read once per side and mini-batch when ``cache`` (a dict keyed by the side's
        assignment) is shared by ``relabel`` and ``correct_classes`` (the predictions do not change in between)."""
        fam, d, a, peer_fam, d_peer = side
        if cache is not None and id(a) in cache:
            return cache[id(a)]
        out = (object_class_max(fam.peer_class_probs(d, a), a.fg_rows, a.n_targets),
               object_class_max(peer_fam.peer_class_probs(d_peer, a), a.fg_rows, a.n_targets))
        if cache is not None:
            cache[id(a)] = out
        return out

    def correct_classes(self, batch: dict, *sides, cache: dict | None = None) -> None:
        """Class targets moved toward the class both models name on a box (``correction.corrected_classes``, each
        model's best positive, ≥ ``class_conf``), with the strength ramped like the forget rate.

        ``sides``: ``(fam, d, a, peer_fam, d_peer)`` per model; ``cache``: see ``_class_maxes``."""
        cfg = self.cfg
        ramp = min(1.0, self.rate / cfg.noise_rate) if cfg.noise_rate > 0 else 1.0
        labels = batch["cls"].view(-1).long()
        for side in sides:
            fam, d, a, peer_fam, d_peer = side
            if a.n_targets == 0:
                continue
            own, peer = self._class_maxes(side, cache)
            targets, moved = corrected_classes(labels.to(peer.device), own, peer, cfg.class_correct * ramp,
                                               float(cfg.class_conf))
            fam.set_class_targets(a, targets, moved)
            self.class_corrected += int(moved.sum())

    def relabel(self, batch: dict, keep, *sides, cache: dict | None = None):
        """``relabel_conf``: each side's dropped objects that both models name as the same other class become kept
        positives of that class (``correction.relabel_dropped``); returns the sides' keep masks.

        ``keep``: each side's keep mask over its positives (None: nothing dropped); ``sides``: ``(fam, d, a, peer_fam,
        d_peer)`` per model, in the order of ``keep``; ``cache``: see ``_class_maxes``.
        """
        labels = _box_classes(batch["cls"], keep[0].device if keep[0] is not None else batch["cls"].device)
        out = []
        for k, side in zip(keep, sides):
            fam, d, a, peer_fam, d_peer = side
            if k is None or a.n_targets == 0:
                out.append(k)
                continue
            rows = a.fg_rows
            own, peer = self._class_maxes(side, cache)  # each model's best positive
            dropped = dropped_objects(k[a.fg], rows, a.n_targets)
            new, moved = relabel_dropped(labels.to(own.device), dropped, own, peer, float(self.cfg.relabel_conf))
            if moved.any():
                fam.set_class_targets(a, torch.nn.functional.one_hot(new, own.shape[1]).float(), moved)
                k = k.clone()
                k[a.fg] = k[a.fg] | moved[rows]
                self.relabelled += int(moved.sum())
            out.append(k)
        return out

    def rebox(self, batch: dict, keep, *sides):
        """``rebox_conf``: each side's dropped objects that both models detect as their labelled class become kept
        positives, trained on the pair's mean box (``correction.rebox_dropped``); returns the sides' keep masks.

        ``keep`` and ``sides`` as in ``relabel`` (which runs first: a relabelled object is no longer dropped).
        """
        label = xywh2xyxy(batch["bboxes"].float())
        out = []
        for k, (fam, d, a, peer_fam, d_peer) in zip(keep, sides):
            if k is None or a.n_targets == 0:
                out.append(k)
                continue
            rows = a.fg_rows
            own, own_c = best_positive_boxes(*fam.peer_boxes(d, a, batch), rows, a.n_targets)
            peer, peer_c = best_positive_boxes(*peer_fam.peer_boxes(d_peer, a, batch), rows, a.n_targets)
            dropped = dropped_objects(k[a.fg], rows, a.n_targets)
            new, moved = rebox_dropped(label.to(own.device), dropped, own, own_c, peer, peer_c,
                                       float(self.cfg.rebox_conf))
            if moved.any():
                fam.set_target_boxes(d, a, new, moved)
                k = k.clone()
                k[a.fg] = k[a.fg] | moved[rows]
                self.reboxed += int(moved.sum())
            out.append(k)
        return out

    def _named_other(self, side, classes: torch.Tensor, cache: dict | None) -> torch.Tensor:
        """(n,) bool, the objects both models name as one class other than ``classes`` at ``extent_conf``."""
        own_p, peer_p = self._class_maxes(side, cache)
        return agreed_other_class(classes.to(own_p.device), own_p, peer_p, float(self.cfg.extent_conf))[1]

    def keep_extents(self, batch: dict, keep, *sides, cache: dict | None = None):
        """``extent_iou``: each side's dropped objects whose extent both models confirm keep their box terms, their
        class terms stay ignored (``correction.confirmed_extents``); with ``extent_class: other`` only those both
        models also name as one other class (``correction.agreed_other_class``), and with ``extent_memory`` did so in
        most readings of the box (``memory.remembered_majority``). Returns each side's (box keep,
        class keep), the class keep None where nothing was confirmed (then one mask governs every term, as without
        the option).

        ``keep`` and ``sides`` as in ``relabel`` (which, with ``rebox``, runs first: what they keep is not dropped);
        ``cache``: see ``_class_maxes``.
        """
        label = xywh2xyxy(batch["bboxes"].float())
        classes = _box_classes(batch["cls"], label.device)
        ids = batch.get("box_id")
        out = []
        for k, side, name in zip(keep, sides, ("f", "g")):
            fam, d, a, peer_fam, d_peer = side
            if k is None or a.n_targets == 0:
                out.append((k, None))
                continue
            named = None  # where both models name one other class for the object (extent_class: other)
            if self.extent_memory is not None and ids is not None:  # every box read, dropped or not
                named = remembered_majority(self.extent_memory[name], ids, self._named_other(side, classes, cache),
                                            a.fg_rows)
            rows = a.fg_rows
            own, own_c = best_positive_boxes(fam.peer_boxes(d, a, batch)[0], fam.peer_confidence(d, a), rows,
                                             a.n_targets)
            peer, peer_c = best_positive_boxes(peer_fam.peer_boxes(d_peer, a, batch)[0],
                                               peer_fam.peer_confidence(d_peer, a), rows, a.n_targets)
            dropped = dropped_objects(k[a.fg], rows, a.n_targets)
            ok = confirmed_extents(label.to(own.device), dropped, own, own_c, peer, peer_c,
                                   float(self.cfg.extent_conf), float(self.cfg.extent_iou))
            if self.cfg.extent_class == "other" and ok.any():  # only where the pair doubts the class, not the box
                ok = ok & (self._named_other(side, classes, cache) if named is None else named)
            if not ok.any():
                out.append((k, None))
                continue
            box = k.clone()
            box[a.fg] = k[a.fg] | ok[rows]
            self.extents_kept += int(ok.sum())
            out.append((box, k))
        return out

    def read_class_confidence(self, batch: dict, labels: torch.Tensor, *sides, cache: dict | None = None) -> None:
        """``class_rates``: add, for every labelled box (not a mined one) with a positive in a side's assignment, the
        mean of both models' probability of its labelled class at that side's best positive on it to ``class_hist``."""
        mined = batch.get("mined")
        for side in sides:
            a = side[2]
            if a.n_targets == 0:
                continue
            own, peer = self._class_maxes(side, cache)
            has = torch.bincount(a.fg_rows.long(), minlength=a.n_targets)[:a.n_targets] > 0
            if mined is not None:
                has &= ~mined.view(-1).bool().to(has.device)
            lab = labels.to(own.device)
            if self.class_hist.device != own.device:  # kept where the predictions are (no copy per batch)
                self.class_hist = self.class_hist.to(own.device)
            conf = (own.gather(1, lab[:, None]) + peer.gather(1, lab[:, None]))[:, 0] / 2
            add_readings(self.class_hist, lab[has], conf[has])

    def update_class_scales(self) -> torch.Tensor | None:
        """``class_rates``: the scales for the coming epoch from the readings since the last call (summed over DDP
        ranks, so every rank drops alike), which are then cleared; None when off."""
        if self.class_hist is None:
            return None
        hist = self.class_hist.clone()
        if world_size() > 1:
            torch.distributed.all_reduce(hist)
        self.class_scales = detectability_scales(hist, ramp=KNOWN_RAMP if self.cfg.class_rates == "known" else None)
        self.class_hist = torch.zeros_like(self.class_hist)
        return self.class_scales

    def __call__(self, preds_f, preds_g, batch: dict, judge_preds=None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Loss of both models on one mini-batch.

        ``judge_preds``: raw outputs ``(f, g)`` of the frozen judges on the same images
        (``correct_gate="agree-frozen"``, once the trainer has taken them), or None.

        Returns:
            loss (torch.Tensor): (6,) f's then g's (box, cls, dfl) × batch size; ``loss.sum()`` is backpropagated,
                and since the models share no parameters each gets exactly the gradient of its own loss.
            items (dict[str, torch.Tensor]): Detached terms plus ``keep_f`` / ``keep_g``, the share of positives kept.
        """
        lf_fam, lg_fam = self.loss_f, self.loss_g
        d_f = lf_fam.decode(preds_f)
        if lg_fam is None:
            a_f = lf_fam.assign(d_f, batch)
            loss, items = lf_fam.masked_loss(d_f, a_f)
            return loss * a_f.n_images, items
        d_g = lg_fam.decode(preds_g)
        if self.rate > 0 and self.cfg.mine_conf is not None:  # objects both see and no label covers become labels
            batch, n = mine_batch(batch, lf_fam.detections(d_f), lg_fam.detections(d_g), float(self.cfg.mine_conf))
            self.mined += n
        a_f = lf_fam.assign(d_f, batch)
        a_g = lg_fam.assign(d_g, batch)
        bs = a_f.n_images
        keep_f = keep_g = ignore_f = ignore_g = None
        if self.rate > 0 and self.cfg.missed_conf is not None:  # both see an object no label covers: not background
            tau = float(self.cfg.missed_conf)
            seen = [c_f > tau for c_f in _as_list(lf_fam.confidence(d_f))]
            seen = [s_f & (c_g > tau) for s_f, c_g in zip(seen, _as_list(lg_fam.confidence(d_g)))]
            a_f = lf_fam.with_background_ignored(a_f, seen)
            a_g = lg_fam.with_background_ignored(a_g, seen)
        cls_f = cls_g = None
        class_maxes = {}  # each side's object class maxima, shared by relabel and correct_classes (_class_maxes)
        labels = None
        if self.class_hist is not None:  # class_rates: read the pair's confidence in every labelled box, every batch
            labels = _box_classes(batch["cls"], a_f.fg.device)
            self.read_class_confidence(batch, labels, (lf_fam, d_f, a_f, lg_fam, d_g),
                                       (lg_fam, d_g, a_g, lf_fam, d_f), cache=class_maxes)
        judges = None if judge_preds is None else (lf_fam.decode(judge_preds[0]), lg_fam.decode(judge_preds[1]))
        collect = self.cfg.rate_cap != "none"  # the scores are needed even at rate 0, to set the next epoch's cap
        if self.rate > 0 or collect:
            sig = self.cfg.select_signal
            groups = self.selection_groups(batch)  # the labelled classes (size_strata: × size strata)
            peer_on_f = lg_fam.selection_terms(d_g, a_f, batch, sig)  # g judges f's positives
            peer_on_g = lf_fam.selection_terms(d_f, a_g, batch, sig)  # f judges g's positives
            if collect and self.memory is None:  # with the memory the trainer fits the cap on its means instead
                self.record_scores(peer_on_f, a_f, groups)
                self.record_scores(peer_on_g, a_g, groups)
            judge_on_f = judge_on_g = None
            if judges is not None and self.cfg.select_judges != "none":  # the frozen g judges f's boxes, and back
                judge_on_f = lg_fam.selection_terms(judges[1], a_f, batch, sig)
                judge_on_g = lf_fam.selection_terms(judges[0], a_g, batch, sig)
            # capped to 0 (rate_cap with select_memory): the memory still reads every box, so the cap can lift again
            read_only = self.rate == 0 and self.memory is not None
            if (self.rate > 0 or read_only) and self.cfg.drop_rule == "both" and self.cfg.coteach_mode == "per-object":
                (keep_f, ignore_f, cls_f), (keep_g, ignore_g, cls_g) = self.joint_keep_masks(
                    peer_on_f, a_f, peer_on_g, a_g, groups, judge_on_f, judge_on_g, batch.get("box_id"), labels)
            elif self.rate > 0 or read_only:
                ids = batch.get("box_id")
                mem_f, mem_g = self.memories(ids)
                keep_f, ignore_f, cls_f = self.keep_masks(peer_on_f, a_f, groups, judge_on_f, ids, mem_f, labels)
                keep_g, ignore_g, cls_g = self.keep_masks(peer_on_g, a_g, groups, judge_on_g, ids, mem_g, labels)
            if read_only:  # nothing is dropped at rate 0
                keep_f = ignore_f = cls_f = keep_g = ignore_g = cls_g = None
            elif self.cfg.relabel_conf is not None and self.cfg.coteach_mode == "per-object":
                keep_f, keep_g = self.relabel(batch, (keep_f, keep_g), (lf_fam, d_f, a_f, lg_fam, d_g),
                                              (lg_fam, d_g, a_g, lf_fam, d_f), cache=class_maxes)
            if not read_only and self.cfg.rebox_conf is not None and self.cfg.coteach_mode == "per-object":
                keep_f, keep_g = self.rebox(batch, (keep_f, keep_g), (lf_fam, d_f, a_f, lg_fam, d_g),
                                            (lg_fam, d_g, a_g, lf_fam, d_f))
            if (not read_only and self.cfg.extent_iou is not None and self.cfg.coteach_mode == "per-object"
                    and self.cfg.drop_terms == "all"):
                (keep_f, cls_f), (keep_g, cls_g) = self.keep_extents(
                    batch, (keep_f, keep_g), (lf_fam, d_f, a_f, lg_fam, d_g), (lg_fam, d_g, a_g, lf_fam, d_f),
                    cache=class_maxes)
        if self.rate > 0 and self.cfg.box_correct > 0:  # after the selection, which judges the labels as given
            self.correct_boxes(batch, (lf_fam, d_f, a_f, lg_fam, d_g), (lg_fam, d_g, a_g, lf_fam, d_f), judges=judges)
        if self.rate > 0 and self.cfg.class_correct > 0:
            self.correct_classes(batch, (lf_fam, d_f, a_f, lg_fam, d_g), (lg_fam, d_g, a_g, lf_fam, d_f),
                                 cache=class_maxes)
        # keep_cls only when split: a family without it (the interface before drop_terms) still works for "all"
        loss_f, items_f = lf_fam.masked_loss(d_f, a_f, keep_f, ignore_f, *([cls_f] if cls_f is not None else []))
        loss_g, items_g = lg_fam.masked_loss(d_g, a_g, keep_g, ignore_g, *([cls_g] if cls_g is not None else []))
        if self.rate > 0 and self.cfg.mutual > 0:  # each model also learns from its peer's predictions
            ramp = min(1.0, self.rate / self.cfg.noise_rate) if self.cfg.noise_rate > 0 else 1.0
            w = float(self.cfg.mutual) * ramp
            where = self.cfg.mutual_where
            loss_f = loss_f + w * lf_fam.mutual_loss(d_f, d_g, a_f, where)
            loss_g = loss_g + w * lg_fam.mutual_loss(d_g, d_f, a_g, where)
        items = dict(items_f)
        items.update({f"g_{k}": v for k, v in items_g.items()})
        # the kept share: of positives with every term kept (split: a positive losing only one group counts as half)
        items["keep_f"] = _kept_share(a_f.fg, keep_f, cls_f)
        items["keep_g"] = _kept_share(a_g.fg, keep_g, cls_g)
        return torch.cat([loss_f, loss_g]) * bs, items


def _box_classes(classes: torch.Tensor, device) -> torch.Tensor:
    """(n,) long labelled class of each target row (``batch["cls"]`` is (n, 1), soft rows (n, 1 + nc): class first)."""
    return (classes[:, 0] if classes.dim() > 1 else classes).long().to(device)


def _spread_keeps(keeps: dict[str, torch.Tensor], spread, fg: torch.Tensor):
    """Per-candidate verdicts (``candidate_keeps``) as ``keep_masks``' (keep, ignore, keep_cls) over the anchors."""
    out = {}
    for name, k in keeps.items():
        mask = torch.zeros_like(fg)
        mask[fg] = k[spread]
        out[name] = mask
    if "all" in out:
        return out["all"], None, None
    return out["box"], None, out["cls"]


def _as_list(x):
    return list(x) if isinstance(x, (list, tuple)) else [x]


def _kept_share(fg: torch.Tensor, keep: torch.Tensor | None, keep_cls: torch.Tensor | None = None) -> torch.Tensor:
    if keep is None:
        return torch.ones((), device=fg.device)
    n = fg.sum()
    kept = (fg & keep).sum().float()
    if keep_cls is not None:
        kept = (kept + (fg & keep_cls).sum().float()) / 2
    return (kept / n.clamp(min=1)).where(n > 0, torch.ones((), device=fg.device)).float()
