"""Co-teaching hyper-parameters: declared once, validated early, kept apart from Ultralytics' own keys (STYLE.md §7).

Ultralytics rejects unknown keys, so these never enter ``trainer.args``. A hyp yaml may hold both kinds:
``split_overrides`` separates them. No key here shares a name with an Ultralytics key (``tests/test_config.py``
checks it against ``DEFAULT_CFG_KEYS``): Ultralytics' ``Model.train`` puts ``mode="train"`` into the overrides, so the
co-teaching mode is ``coteach_mode`` (the CLI flag stays ``--mode``).
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

MODES = ("per-object", "per-image", "none", "soft")
SELECTS = ("object", "anchor")
TERMS = ("box", "cls", "dfl", "obj")
SIGNALS = ("hard", "weighted")
REDUCES = ("mean", "min", "max", "sum")
COMBINES = ("sum", "max-rank")
DROP_OBJ = ("ignore", "background", "positive")
DROP_TERMS = ("all", "split")
RATE_CAPS = ("none", "mixture")
BALANCES = ("none", "class", "median")
DROP_RULES = ("peer", "both")
PAIR_MISS_RATE = 0.15  # miss_rate of a per-object pair when unset (session 59: every profile, 3 seeds)
MAX_MISS_RATE = 0.9  # miss_rate: a prior over this calls every labelled box a tenth of its class, a typo not a belief
CORRECT_GATES = ("conf", "agree", "agree-median", "agree-frozen")
# (agree_floor, agree_margin) of each gate when unset: the frozen judges with a floor were measured only as (0.1, 0.1)
# (benchmarks/README.md, "Frozen judges and a floor"); the live gates, and the review queue's suggested fix under the
# conf gate, keep the (0.0, 0.2) they were measured with
AGREE_DEFAULTS = {"agree": (0.0, 0.2), "agree-median": (0.0, 0.2), "agree-frozen": (0.1, 0.1)}
SELECT_JUDGES = ("none", "max")
BOX_GAINS = ("noisy", "ultralytics")
MUTUAL_WHERE = ("all", "background")
REFINE_GATES = ("none", "box", "class", "spread", "persist")  # refine_gate, i.e. refine.RefineConfig.rebox_gate
REFINE_ADD_CONF = 0.6  # the refinement's add gate: refine_add, i.e. refine.RefineConfig.add_conf (one default for both)
EXTENT_CLASSES = ("any", "other")
CLASS_RATES = ("none", "confidence", "known")
BOX_TERMS = ("box", "dfl")  # where the object is: dropped together under drop_terms=split
CLASS_TERMS = ("cls", "obj")  # what (and whether) it is


@dataclass
class CoTeachConfig:
    """Settings of per-object co-teaching (../shared/method.md, Algorithm 1).

    Attributes:
        coteach_mode: ``per-object`` (the paper), ``per-image`` (standard co-teaching, Han et al. 2018), ``none`` (plain
            training of one model: the paper's "Base") or ``soft`` (one model on the teacher's auto labels with its
            per-class scores as soft targets: the paper's "Soft Distillation", ``soft.py``).
        select: ``object`` ranks ground-truth boxes (the peer's loss aggregated over the anchors assigned to each box,
            whole boxes kept or dropped); ``anchor`` ranks positive anchors one by one.
        select_loss: terms of l_sel joined by ``+``: ``box`` (1 − CIoU), ``cls`` (BCE vs the hard one-hot label),
            ``dfl``; ``obj`` only for heads with objectness.
        select_signal: ``hard`` (the paper's definitions) or ``weighted`` (Ultralytics' assigner-weighted terms; an
            ablation: it ranks hallucinated boxes as clean).
        select_combine: how the terms make one score: ``sum`` (the paper's λ-weighted l_sel) or ``max-rank`` (each
            term ranked among the batch's candidates, a candidate scored by its worst term; no λ needed).
        object_reduce: aggregation of each term over an object's anchors when ``select == "object"``.
        drop_terms: what a dropped object loses (per-object mode): ``all`` (the paper: every term; the object is
            ignored) or ``split`` (beyond the paper: the box terms (box, dfl) and the class terms (cls, obj) of l_sel
            are ranked apart, and an object whose box the peer rejects keeps its class/objectness supervision and
            vice versa; a loose box is then still taught as an object of its class).
        box_correct, correct_conf: beyond the paper (issue 12): a box target moves toward the peer's box of the
            object by ``box_correct · ramp · c`` where the peer's confidence ``c`` in its class is ≥ ``correct_conf``
            and its box overlaps the label (IoU ≥ 0.5); ``ramp = r_e / r̂`` (``correction.py``). 0 turns it off.
        correct_gate, agree_margin: which boxes box correction moves: ``conf`` (the peer's confidence, above), ``agree``
            (where the two models agree with each other more than either agrees with the label, by a gap in IoU; full
            strength at ``agree_margin``; ``correction.agreement_weights``), ``agree-median`` (that gap measured from
            the batch's median gap, when positive) or ``agree-frozen`` (the gap of two *frozen* judges, snapshots of
            both EMA models taken when the forget rate reaches r̂, and the target moves toward their mean box: the
            judges never learn from the moved targets, so the gate cannot feed itself). ``agree_floor``: a gap up to
            this moves nothing (the weight is ``min(1, (gap − floor) / margin)``). Unset, both come from the gate
            (``AGREE_DEFAULTS``): floor 0.1 and margin 0.1 for ``agree-frozen``, 0.0 and 0.2 otherwise.
        select_judges, judge_epoch: beyond the paper (issue 12): ``max`` ranks each candidate (per-object mode) by
            the larger of two ranks in the mini-batch, each of a score divided by its class's median: its peer's, and
            that of the peer's *judge*, a frozen snapshot of the peer's EMA model taken at the start of epoch
            ``judge_epoch`` (None: when the forget rate reaches r̂). The live pair learns to fit labels it was once
            right to doubt (on the demo a consistently hallucinated kind of object); the judge keeps its early doubt.
            ``none``: the live peer alone (the paper). The judges are the ones ``agree-frozen`` box correction uses.
        select_memory: beyond the paper (issue 12): per-object selection ranks each train box on the running mean of
            every score its peer gave it so far (the class-centred score that is ranked; ``memory.py``), not on this
            mini-batch's reading alone, so a box the peer doubted early stays doubted after the peer has learned to fit
            it. The value is the decay β: 1 the plain mean over all readings, β < 1 a moving average over about
            ``1 / (1 − β)`` readings. ``None`` (the paper): this mini-batch's score. Other modes ignore it.
        class_correct, class_conf: beyond the paper (issue 12): where *both* models name the same other class for a
            box (each its best positive on it, probability ≥ ``class_conf``), its class target becomes
            ``(1 − w)·onehot(label) + w·onehot(that class)``, ``w = class_correct · ramp``
            (``correction.corrected_classes``). 0 turns it off (the paper). Default on, 1.0 at 0.5 (session 22,
            README "Why these defaults": wrong-class labels +58 % of their gap on 3 seeds, the default mix +28 %, clean
            labels within 0.002 of the pair without it); a 0.3 gate moves more boxes and cost the mix 0.002–0.008.
        relabel_conf: beyond the paper (issue 12): an object the selection drops is kept, and trained as another
            class, where *both* models name that same class with at least this probability (a wrong-class box has the
            right extent; each model reads its best positive on the box, ``correction.relabel_dropped``); ``None``
            (the paper) ignores every dropped object.
            Per-object mode with ``drop_terms: all`` only.
        rebox_conf: beyond the paper (issue 12): an object the selection drops is kept, and trained on the pair's mean
            box, where *both* models detect its labelled class with at least this probability (each its best positive
            on the box) and their two boxes agree (IoU ≥ 0.7) and still cover the label (IoU ≥ 0.4): what they doubt
            is then the box's extent, not the object (a loose box; ``correction.rebox_dropped``). ``None`` (the
            paper) ignores every dropped object. Runs after ``relabel_conf``. Per-object mode with ``drop_terms: all``
            only.
        extent_iou, extent_conf: beyond the paper (issue 12): an object the selection drops keeps its *box* terms (its
            class terms stay ignored) where each model's most confident positive on it, in any class, is at least
            ``extent_conf`` and covers the label at IoU ≥ ``extent_iou`` (``correction.confirmed_extents``): both see
            an object with that extent, so what is in doubt is its class (a wrong-class box) or nothing (a clean box
            dropped for being hard). A hallucinated or loose box stays dropped whole. ``None`` (the paper) ignores
            every dropped object whole. Runs after ``relabel_conf`` and ``rebox_conf``. Per-object mode with
            ``drop_terms: all`` only.
        extent_class: which confirmed extents keep their box terms: ``other`` (the default since session 32: only
            where both models also name the same class other than the label, ``correction.agreed_other_class`` at
            ``extent_conf``: a wrong-class box, whose extent is right; a clean box dropped for being hard, which the
            pair names as labelled, stays dropped whole) or ``any`` (every one, sessions 30-31). Measured in
            benchmarks/README.md, "Keeping the box terms only where the pair names another class".
        extent_memory: with ``extent_class: other``, the pair's naming of another class must also hold over the run,
            not in one mosaic alone: every train box keeps a running mean (decay β, as ``select_memory``;
            ``memory.py``) of whether both models named one other class for it, each time it had a positive, and a
            dropped box keeps its box terms only where that mean is at least one half. ``None``: this batch's naming
            alone (session 32).
        mutual: beyond the paper (issue 12): mutual learning; each model's predictions are also pulled toward its
            peer's detached ones at every anchor (class scores, objectness, the anchor-free head's edge distributions
            at its positives; ``mutual.py``), with this weight × the forget-rate ramp. 0 (the paper) turns it off.
            ``mutual_where``: ``all`` (every anchor) or ``background`` (the class and objectness terms only where this
            model has no positive, i.e. where the label says nothing is there; the edge term is unchanged).
        missed_conf: beyond the paper (issue 12): background anchors (anchor head: cells) where *both* models
            predict an object with confidence above this are left out of the background term, as a missed object
            there would be (never taught as background); ``None`` turns it off. Active once the forget rate is > 0.
        miss_rate: beyond the paper: the share ``m`` of objects the labels are believed to miss (a prior, like
            ``noise_rate``). The positives' class targets (anchor head: objectness targets, the term that teaches
            missed objects as background) are divided by ``1 − m`` and capped at 1: the positive-unlabelled correction
            of the background term's bias (``missing.py``). From the first epoch, in every mode, plain training too.
            0 (the paper) turns it off. Unset: ``PAIR_MISS_RATE`` (0.15) for a per-object pair, the default since
            session 59 (README "Why these defaults"), and 0 in every other mode, where it was not measured as a
            default (plain training: the share itself, ``--miss-rate M``).
        select_balance: beyond the paper (issue 15), default ``median``: the whole mini-batch is ranked at once on each
            candidate's score divided by its class's median score in the batch (``selection.center_per_group``), so
            what is unusually bad *for its class* goes, with no quota per class; ``none`` (the paper) ranks the raw
            scores, which on the demo drops most boxes of its hardest (smallest) class even when no box is noisy;
            ``class`` ranks each labelled class apart (every class loses ``r_e`` of its own). Per-image mode ranks
            images and ignores it. Without the batch's classes ``median`` is the paper's ranking (one class).
        size_strata: beyond the paper (issue 12): with ``select_balance`` ``median`` or ``class``, the groups are
            (class, size stratum) instead of classes: the train labels are cut into this many equal-count strata by
            the square root of their area (``selection.size_edges``, once at the start), and each box is compared
            with boxes of its class and size (``selection.strata_groups``). Small boxes have larger losses whatever
            their labels, so a median per class alone spends the forget rate on each class's smallest boxes. 1 (the
            default): classes only.
        class_rates: beyond the paper (issue 12): ``none`` (the paper) spends the forget rate wherever the ranking
            puts it; ``confidence`` lets each class keep only a share of the drops the ranking gives it, the pair's
            median confidence in the class's labelled boxes over the previous epoch divided by the largest class's
            (``class_rates.py``, ``selection.scale_drops``): a class the pair barely detects, whose small-loss ranking
            is noise, loses few of its boxes. ``known`` reads that ratio as a gate: a class under half the top
            class's median keeps every box, one over three quarters loses its full share, linear in between
            (``class_rates.KNOWN_RAMP``). Per-object mode only.
        drop_rule: who decides that an object is dropped (per-object mode, ``select=object``): ``peer`` (the paper:
            each model loses what its peer ranks among the worst) or ``both`` (beyond the paper, issue 15: an object is
            dropped, for both models, only when each model ranks it among the worst; where one model has no positive
            on it, it is kept). On labels with nothing wrong the two rankings overlap little, so little is dropped;
            boxes that are plainly wrong are ranked high by both. Other modes ignore it.
        box_gains: the anchor-free head's ``box`` and ``dfl`` loss gains, each where not given: ``ultralytics`` (the
            default: its 7.5 and 1.5) or ``noisy`` (beyond the paper, issue 12; every mode, plain training included:
            ``box`` 3.0, ``dfl`` 3.0, i.e. less weight on the CIoU term, which fits each loose box as drawn, and more
            on the distribution-focal term). ``noisy`` converges faster on noisy boxes and pays on short schedules
            (25 epochs on the demo) but is neutral at 50 epochs and costs at 100 (benchmarks/README.md, "Training
            length"), so it is opt-in since session 12. A ``box`` or ``dfl`` the user gives always wins; the anchor
            head keeps its own gains (the paper's) either way.
        mine_conf: beyond the paper (issues 12, 15), default 0.5: once the forget rate is > 0, objects that *both*
            models detect above this confidence (same class, IoU ≥ 0.5 between them) and no label overlaps (IoU < 0.3)
            are added to the mini-batch's targets as boxes (co-mining of missed objects, ``mining.py``); ``None`` (the
            paper) turns it off. Pairs only: plain training (``none``) and ``soft`` never mine.
        mine_pool: beyond the paper (issue 12), off (``None``) by default: at the start of every epoch with a forget
            rate > 0 both EMA models detect on every train image without augmentation, and an object both find at
            ``mine_conf`` that no label covers, found in this many passes in a row, joins that image's labels (in
            memory, for every augmented view of it; no label file changes) until a pass misses it (``mining.update_pool``,
            ``trainer.refresh_mined_pool``). The live per-batch mining only sees the current crop of a mosaic; the pool
            keeps what the pair agrees on. Costs one augmentation-free pass of both models over the train split per
            epoch. ``last.pt`` carries the candidates and their streaks (``--resume`` goes on from them);
            single-process only (no DDP).
        refine_every, refine_start: beyond the paper (issue 12), every 5 epochs by default since session 43 (``None``
            turns it off: the paper, the labels as given for the whole run; pairs only, plain training and ``soft``
            never refine): the in-run form of ``--refine-rounds``. At the start of epoch ``refine_start + 1`` (None:
            T_k, when the forget rate reaches r̂) and every ``refine_every`` epochs after it, both EMA models review the
            train split's *given* labels (``review.build_review``, written to ``refine/review_e<E>.csv``, E the epochs
            done), and the review's refinement (``refine.RefineConfig`` defaults: relabel, move to the pair's detection,
            add) replaces the labels the run trains on (in memory; no label file changes) until the next refinement.
            Each refinement starts from the given labels again, never from its own output, so an error is not carried
            forward. A refined box keeps its box's selection memory. ``last.pt`` carries the refined labels
            (``--resume`` trains on them). Under DDP rank 0 reviews and every rank trains on its refinement.
        refine_gate: which labels the in-run refinement's box rule may move (``refine.RefineConfig.rebox_gate``):
            ``class`` (the default since session 51: only classes whose median such gap is above 0, so a class whose
            labels the pair mostly agrees with keeps its boxes as given), ``none`` (any the rule takes; the default
            of sessions 43-50 and of ``python -m yolov5_coteach.refine``), ``box`` (only where the two models'
            detections agree with each other better than with the label) or ``spread``
            (only labels the pair disagrees with more than its two models disagree with each other on 90 % of the
            class's objects) or ``persist`` (only labels the rule would also have moved at the review before: a
            loose label is off the same way at every review, a good label the pair draws badly mostly is not; one
            review more, without a refinement, runs ``refine_every`` epochs before the first refinement).
        refine_recall: with ``refine_every``, the box rule moves a class's labels only where the pair finds at least
            this share of them (``refine.RefineConfig.rebox_recall``, ``refine.known_classes``); None: any class.
        refine_add: with ``refine_every``, the refinement's add rule (``refine.RefineConfig.add_conf``, 0.6): an
            unlabelled object both models detect as one class (IoU ≥ 0.5 between them, no label at IoU ≥ 0.3) at this
            mean confidence becomes a label; None adds nothing (the refinement then only relabels and moves boxes).
            The review lists an unlabelled detection only where both models reach ``review_conf``, so under it the
            gate is ``review_conf`` in effect (a warning says so).
        noise_rate: r̂, the estimated share of noisy positives (paper: 0.2).
        rate_cap: beyond the paper (issue 15): ``mixture`` caps each epoch's forget rate by the share of the high-loss
            mode of a 2-Gaussian mixture on the previous epoch's selection scores, and at 0 when the scores have no
            separated second mode (``schedule.mixture_cap``): nothing is dropped when the boxes the peer would drop
            do not look different from the kept ones. With ``select_memory`` the mixture is fitted on every read
            box's running mean instead (both memories), and the cap grows from 0 at Ashman's D = 1 to the high mode's
            weight at D = 2 (``schedule.MEMORY_SEPARATION``); the memory keeps reading at rate 0, so the cap can lift
            again. ``none``: the paper's schedule. Unset (None): ``mixture`` with ``select_memory`` in per-object
            mode (measured: it keeps the memory's gain on noisy labels and drops nothing once clean labels show no
            second mode), else ``none``.
        ramp_epochs: T_k, epochs over which the forget rate ramps from 0 to r̂; ``None`` (the default, for every
            entry point) means half of the run's epochs, the paper's 150 of 300 (``resolve_ramp``).
        sel_box, sel_cls, sel_dfl, sel_obj: λ weights of l_sel (paper: λ_box 0.05, λ_cls 0.3, λ_obj 0.7).
        obj, anchor_t, autoanchor, drop_obj: the anchor-based head only (``--cfg yolov5*-anchor.yaml``): objectness
            gain (upstream's hyp ``obj``, scaled as its train.py), the anchor-target ratio limit, whether AutoAnchor may
            re-fit the anchors, and what a dropped positive's objectness is taught: ``ignore`` (its cell leaves the
            BCE), ``background`` (taught as no object) or ``positive`` (still an object; only box and class dropped).
    """

    coteach_mode: str = "per-object"  # per-object | per-image | none | soft
    select: str = "object"  # object | anchor (per-object mode only)
    select_loss: str = "box+cls"  # l_sel terms, '+'-joined from box, cls, dfl, obj
    select_signal: str = "hard"  # hard (paper) | weighted (Ultralytics' assigner-weighted terms, ablation)
    select_combine: str = "sum"  # sum (paper: λ-weighted) | max-rank (worst per-term rank)
    object_reduce: str = "mean"  # mean | min | max | sum over an object's anchors
    drop_terms: str = "all"  # all (paper) | split (box and class terms selected apart)
    select_balance: str = "median"  # median (beyond the paper, issue 15) | none (paper: one raw ranking) | class
    size_strata: int = 1  # select_balance median / class: groups are (class, size stratum) with this many strata
    class_rates: str = "none"  # none (paper) | confidence (drops scaled by the pair's confidence) | known (gated by it)
    drop_rule: str = "peer"  # peer (paper: the peer's ranking drops) | both (dropped only if both models rank it worst)
    box_gains: str = "ultralytics"  # anchor-free head, unless box/dfl are given: ultralytics (7.5, 1.5) | noisy (3, 3)
    noise_rate: float = 0.2  # r̂ (paper 0.2)
    rate_cap: str | None = None  # none (paper) | mixture (cap r_e by the high-loss mode's share, 0 without one);
    # None: mixture with select_memory in per-object mode (the cap on the memory's means), else none
    ramp_epochs: int | None = None  # T_k; None = half of the epochs (paper: 150 of 300)
    sel_box: float = 0.05  # λ_box in l_sel (paper)
    sel_cls: float = 0.3  # λ_cls in l_sel (paper)
    sel_dfl: float = 0.05  # λ_dfl in l_sel, used only when 'dfl' is a selection term
    sel_obj: float = 0.7  # λ_obj in l_sel, used only with an objectness head
    weights_g: str | None = field(default=None)  # optional .pt for the second model (else built from the cfg)
    cpu_threads: int | None = None  # CPU training threads; None = all cores (Ultralytics would leave one idle)
    obj: float = 0.7  # anchor head: objectness gain (upstream hyp.scratch-high)
    anchor_t: float = 4.0  # anchor head: anchor-target wh ratio limit (upstream)
    autoanchor: bool = True  # anchor head: re-fit anchors when the best possible recall < 0.98 (never on resume)
    drop_obj: str = "ignore"  # anchor head: a dropped positive's objectness: ignore | background | positive
    box_correct: float = 0.0  # box correction by the peer: blend strength at full ramp and confidence (0 = off)
    class_correct: float = 1.0  # class correction by the peer: soft-target strength (0 = off, the paper)
    correct_conf: float = 0.5  # box correction (conf gate): the peer's mean confidence needed to move a box
    class_conf: float = 0.5  # class correction: the probability both models need for the other class
    correct_gate: str = "conf"  # box correction: conf (peer sure of the class) | agree (models agree off the label)
    #                             | agree-median (that agreement measured from the batch's median)
    #                             | agree-frozen (the agreement of frozen snapshots of both models, taken at T_k)
    agree_margin: float | None = None  # box correction, agree gates: the IoU gap above the floor at which the full
    #                                    strength is reached; None: the gate's own (AGREE_DEFAULTS)
    agree_floor: float | None = None  # box correction, agree gates: a gap up to this moves nothing; None: the gate's own
    select_judges: str = "none"  # per-object selection: none (the live peer ranks) | max (the live peer's or the
    #                              frozen judge's rank of the class-centred score, whichever is worse)
    judge_epoch: int | None = None  # epoch whose start freezes the judges; None: when the forget rate reaches r̂
    select_memory: float | None = None  # per-object selection: rank each box on the running mean of its peer's
    #                                     scores over the run, decay β in (0, 1] (1: plain mean); None: this batch's
    relabel_conf: float | None = None  # keep a dropped box under the class both models give it above this (off)
    rebox_conf: float | None = None  # keep a dropped box on the pair's box where both detect its class above this
    extent_iou: float | None = None  # keep a dropped box's box terms where both models' detections cover it this well
    extent_conf: float = 0.5  # ... each detection's confidence in any class at least this
    extent_class: str = "other"  # ... only where both also name one other class (other) | for every such box (any)
    extent_memory: float | None = None  # ... and (other) only where they did so in most readings of the box, decay β
    missed_conf: float | None = None  # ignore background where both models score an object above this (off: None)
    miss_rate: float | None = None  # share of objects the labels miss: positive targets / (1 - m) (0: off; unset:
    # PAIR_MISS_RATE for a per-object pair, 0 otherwise)
    mine_conf: float | None = 0.5  # add boxes both models detect above this and no label covers (paper: None, off)
    mine_pool: int | None = None  # mined boxes both EMA models find in this many epoch-start passes in a row join
    #                               the image's labels (off: None)
    mutual: float = 0.0  # mutual learning: weight of the pull toward the peer's predictions (0 = off, the paper)
    mutual_where: str = "all"  # mutual learning's class terms: all anchors | background (off this model's positives)
    review: bool = True  # pairs: write review.csv (every train box's verdict, confident unlabelled detections) at the end
    review_conf: float = 0.5  # review queue: confidence both models need for an unlabelled detection to be listed
    refine_every: int | None = 5  # in-run refinement: the pair's refined labels replace the given ones every this
    #                               many epochs (off: None; pairs only)
    refine_start: int | None = None  # ... first after this many epochs; None: T_k (ramp_epochs)
    refine_gate: str = "class"  # ... which labels its box rule may move: class (since session 51) | none (any) | box |
    #                             spread | persist
    refine_recall: float | None = None  # ... and only in classes the pair finds at least this share of (None: any)
    refine_add: float | None = REFINE_ADD_CONF  # ... and adds the unlabelled objects both models detect at this
    #                                             mean confidence (refine.RefineConfig.add_conf; off: None)
    soft_min_score: float = 0.1  # soft mode: auto labels whose best class score is below this are not targets
    noise_log: str = "auto"  # noise.json of injected noise: 'auto' (found next to the train images), 'none', or a path

    def __post_init__(self):
        """Validate every field, naming the key in the error."""
        self.validate()

    @property
    def terms(self) -> tuple[str, ...]:
        """The selection-loss terms as a tuple, e.g. ``("box", "cls")``."""
        return tuple(t.strip() for t in self.select_loss.split("+") if t.strip())

    @property
    def weights(self) -> dict[str, float]:
        """λ of each selection term, e.g. ``{"box": 0.05, "cls": 0.3}``."""
        return {t: float(getattr(self, f"sel_{t}")) for t in self.terms}

    @property
    def needs_judges(self) -> bool:
        """Whether training takes frozen judges: for the ``agree-frozen`` gate or for judged selection."""
        return (self.correct_gate == "agree-frozen" and float(self.box_correct) > 0) or self.select_judges != "none"

    def validate(self) -> CoTeachConfig:
        """Raise ``ValueError`` naming the offending key if any value is out of range."""
        def _in(key, allowed):
            if getattr(self, key) not in allowed:
                raise ValueError(f"coteach key '{key}' must be one of {allowed}, got {getattr(self, key)!r}")

        _in("coteach_mode", MODES)
        _in("select", SELECTS)
        _in("select_signal", SIGNALS)
        _in("select_combine", COMBINES)
        _in("object_reduce", REDUCES)
        _in("drop_obj", DROP_OBJ)
        _in("drop_terms", DROP_TERMS)
        derived = self.__dict__.setdefault("_derived", {})  # key -> the value validate filled in for an unset key
        if self.rate_cap is None:  # the memory's budget: drop only what its means separate (benchmarks/README.md)
            self.rate_cap = "mixture" if self.select_memory is not None and self.coteach_mode == "per-object" else "none"
            derived["rate_cap"] = self.rate_cap
        _in("rate_cap", RATE_CAPS)
        _in("select_balance", BALANCES)
        _in("drop_rule", DROP_RULES)
        _in("class_rates", CLASS_RATES)
        if self.class_rates != "none" and self.coteach_mode != "per-object":
            raise ValueError(f"coteach key 'class_rates: {self.class_rates}' needs coteach_mode per-object (it scales "
                             f"the drops of each labelled class), got {self.coteach_mode}")
        _in("box_gains", BOX_GAINS)
        if self.drop_rule == "both" and self.coteach_mode == "per-object" and self.select != "object":
            raise ValueError("coteach key 'drop_rule: both' needs select: object (the two models must rank the same "
                             f"candidates, ground-truth boxes; their positive anchors differ), got select: {self.select}")
        if float(self.anchor_t) <= 1.0:
            raise ValueError(f"coteach key 'anchor_t' must be > 1, got {self.anchor_t}")
        if float(self.obj) < 0:
            raise ValueError(f"coteach key 'obj' must be >= 0, got {self.obj}")
        bad = [t for t in self.terms if t not in TERMS]
        if bad or not self.terms:
            raise ValueError(f"coteach key 'select_loss' must be '+'-joined terms from {TERMS}, got {self.select_loss!r}")
        if not 0.0 <= float(self.noise_rate) < 1.0:
            raise ValueError(f"coteach key 'noise_rate' must be in [0, 1), got {self.noise_rate}")
        if self.ramp_epochs is not None and int(self.ramp_epochs) < 0:
            raise ValueError(f"coteach key 'ramp_epochs' must be >= 0, got {self.ramp_epochs}")
        for k in ("box_correct", "class_correct", "correct_conf", "class_conf"):
            if not 0.0 <= float(getattr(self, k)) <= 1.0:
                raise ValueError(f"coteach key '{k}' must be in [0, 1], got {getattr(self, k)}")
        _in("correct_gate", CORRECT_GATES)
        floor, margin = AGREE_DEFAULTS.get(self.correct_gate, AGREE_DEFAULTS["agree"])
        for key, default in (("agree_floor", floor), ("agree_margin", margin)):
            value = getattr(self, key)
            if value is None:
                value = derived[key] = default
            setattr(self, key, float(value))
        if not 0.0 < float(self.agree_margin) <= 1.0:
            raise ValueError(f"coteach key 'agree_margin' must be in (0, 1], got {self.agree_margin}")
        if not 0.0 <= float(self.agree_floor) < 1.0:
            raise ValueError(f"coteach key 'agree_floor' must be in [0, 1), got {self.agree_floor}")
        _in("select_judges", SELECT_JUDGES)
        if self.judge_epoch is not None and int(self.judge_epoch) < 1:
            raise ValueError(f"coteach key 'judge_epoch' must be >= 1 (or None), got {self.judge_epoch}")
        if self.select_memory is not None:
            if not 0.0 < float(self.select_memory) <= 1.0:
                raise ValueError(f"coteach key 'select_memory' must be in (0, 1] (the decay β) or None, "
                                 f"got {self.select_memory}")
            if self.coteach_mode == "per-object" and (self.select != "object" or self.drop_terms != "all"):
                raise ValueError("coteach key 'select_memory' needs select: object and drop_terms: all (one score per "
                                 f"train box), got select: {self.select}, drop_terms: {self.drop_terms}")
            self.select_memory = float(self.select_memory)
        if isinstance(self.size_strata, bool) or int(self.size_strata) != self.size_strata or self.size_strata < 1:
            raise ValueError(f"coteach key 'size_strata' must be an integer >= 1, got {self.size_strata}")
        self.size_strata = int(self.size_strata)
        if self.size_strata > 1 and self.select_balance == "none":
            raise ValueError("coteach key 'size_strata' needs select_balance median or class (groups to cut), got none")
        _in("mutual_where", MUTUAL_WHERE)
        _in("refine_gate", REFINE_GATES)
        _in("extent_class", EXTENT_CLASSES)
        if not 0.0 <= float(self.mutual) <= 10.0:
            raise ValueError(f"coteach key 'mutual' must be in [0, 10] (0 = off), got {self.mutual}")
        if self.miss_rate is None:  # a pair's prior; one model's default is the paper's (nothing believed missed)
            self.miss_rate = PAIR_MISS_RATE if self.coteach_mode == "per-object" else 0.0
            derived["miss_rate"] = self.miss_rate
        m = self.miss_rate
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0.0 <= float(m) <= MAX_MISS_RATE:
            raise ValueError(f"coteach key 'miss_rate' must be a number in [0, {MAX_MISS_RATE}] (the share of objects "
                             f"the labels miss; 0 = off), got {m!r}")
        self.miss_rate = float(m)
        for key in ("missed_conf", "mine_conf", "relabel_conf", "rebox_conf", "extent_iou"):
            v = getattr(self, key)
            if v is not None and not 0.0 < float(v) < 1.0:
                raise ValueError(f"coteach key '{key}' must be in (0, 1) or None, got {v}")
        if self.mine_pool is not None:
            if isinstance(self.mine_pool, bool) or int(self.mine_pool) != self.mine_pool or int(self.mine_pool) < 1:
                raise ValueError(f"coteach key 'mine_pool' must be an integer >= 1 (epochs in a row) or None, "
                                 f"got {self.mine_pool}")
            if self.mine_conf is None:
                raise ValueError("coteach key 'mine_pool' needs mine_conf (the confidence both models need), got None")
            self.mine_pool = int(self.mine_pool)
        for key in ("refine_every", "refine_start"):
            v = getattr(self, key)
            if v is not None:
                if isinstance(v, bool) or int(v) != v or int(v) < 1:
                    raise ValueError(f"coteach key '{key}' must be an integer >= 1 (epochs) or None, got {v}")
                setattr(self, key, int(v))
        if self.refine_start is not None and self.refine_every is None:
            raise ValueError("coteach key 'refine_start' needs refine_every (how often to refine), got None")
        if not 0.0 < float(self.extent_conf) < 1.0:
            raise ValueError(f"coteach key 'extent_conf' must be in (0, 1), got {self.extent_conf}")
        if self.extent_memory is not None:
            if not 0.0 < float(self.extent_memory) <= 1.0:
                raise ValueError(f"coteach key 'extent_memory' must be in (0, 1] (the decay β) or None, "
                                 f"got {self.extent_memory}")
            if self.extent_iou is None or self.extent_class != "other":
                raise ValueError("coteach key 'extent_memory' remembers the pair's naming of another class: it needs "
                                 f"extent_iou and extent_class: other, got extent_iou: {self.extent_iou}, "
                                 f"extent_class: {self.extent_class}")
            self.extent_memory = float(self.extent_memory)
        for key in ("relabel_conf", "rebox_conf", "extent_iou"):
            if getattr(self, key) is not None and self.coteach_mode == "per-object" and self.drop_terms != "all":
                raise ValueError(f"coteach key '{key}' needs drop_terms: all (a box is dropped or kept whole), got "
                                 f"drop_terms: {self.drop_terms}")
        for key in ("refine_recall", "refine_add"):
            if getattr(self, key) is not None and not 0.0 < float(getattr(self, key)) <= 1.0:
                raise ValueError(f"coteach key '{key}' must be in (0, 1] or None, got {getattr(self, key)}")
        if not 0.0 < float(self.review_conf) < 1.0:
            raise ValueError(f"coteach key 'review_conf' must be in (0, 1), got {self.review_conf}")
        if self.refine_add is not None and float(self.refine_add) < float(self.review_conf):
            warnings.warn(f"coteach key 'refine_add' ({self.refine_add}) is under review_conf ({self.review_conf}): the "
                          "review lists only detections both models make at review_conf, so the refinement adds those; "
                          "lower review_conf too for the gate asked for", stacklevel=2)
        if not 0.0 <= float(self.soft_min_score) < 1.0:
            raise ValueError(f"coteach key 'soft_min_score' must be in [0, 1), got {self.soft_min_score}")
        if self.cpu_threads is not None and int(self.cpu_threads) < 1:
            raise ValueError(f"coteach key 'cpu_threads' must be >= 1, got {self.cpu_threads}")
        for k in ("sel_box", "sel_cls", "sel_dfl", "sel_obj"):
            if float(getattr(self, k)) < 0:
                raise ValueError(f"coteach key '{k}' must be >= 0, got {getattr(self, k)}")
        self.noise_rate = float(self.noise_rate)
        self.ramp_epochs = None if self.ramp_epochs is None else int(self.ramp_epochs)
        self.judge_epoch = None if self.judge_epoch is None else int(self.judge_epoch)
        return self

    def refine_config(self):
        """The ``refine.RefineConfig`` of the in-run refinement (and of ``--refine-rounds``): its defaults with this
        run's gates (``refine_gate``, ``refine_recall``, ``refine_add``)."""
        from .refine import RefineConfig

        return RefineConfig(rebox_gate=self.refine_gate,
                            rebox_recall=None if self.refine_recall is None else float(self.refine_recall),
                            add_conf=None if self.refine_add is None else float(self.refine_add))

    def resolve_ramp(self, epochs: int) -> CoTeachConfig:
        """Fix ``ramp_epochs`` for a run of ``epochs`` epochs if unset: half of them, at least 1 (the paper: 150/300)."""
        if self.ramp_epochs is None:
            self.ramp_epochs = max(1, int(epochs) // 2)
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of all fields (saved next to the run and inside checkpoints)."""
        return dataclasses.asdict(self)

    def given(self) -> dict[str, Any]:
        """``to_dict`` without the values ``validate`` filled in for unset keys (``rate_cap``, ``agree_floor``,
        ``agree_margin``, ``miss_rate``), so that merging other keys into it and building anew resolves those for the
        new settings, e.g. the ``agree-frozen`` gate's own floor when an override switches the gate, or a pair's
        missed-object prior when an override switches the mode."""
        derived = self.__dict__.get("_derived", {})
        return {k: v for k, v in self.to_dict().items() if not (k in derived and derived[k] == v)}

    @classmethod
    def keys(cls) -> set[str]:
        """Names of all co-teaching keys."""
        return {f.name for f in dataclasses.fields(cls)}

    @classmethod
    def unknown_keys(cls, d: dict[str, Any]) -> list[str]:
        """Keys of ``d`` that are no co-teaching key (a checkpoint's legacy ``mode`` counts as known), sorted."""
        return sorted(set(d) - cls.keys() - ({"mode"} if "coteach_mode" not in d else set()))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CoTeachConfig:
        """Build from a dict, rejecting unknown keys by name (a checkpoint's legacy ``mode`` is read as ``coteach_mode``)."""
        d = dict(d)
        if "mode" in d and "coteach_mode" not in d:
            d["coteach_mode"] = d.pop("mode")
        unknown = cls.unknown_keys(d)
        if unknown:
            raise ValueError(f"unknown coteach keys {unknown}; valid keys are {sorted(cls.keys())}")
        return cls(**d)


def split_overrides(overrides: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split a mixed dict into (Ultralytics overrides, co-teaching keys).

    Args:
        overrides (dict): Keys of both kinds, e.g. from a hyp yaml or ``CoTeachTrainer(overrides=...)``.

    Returns:
        (tuple[dict, dict]): Ultralytics keys, co-teaching keys.
    """
    ours = CoTeachConfig.keys()
    ul = {k: v for k, v in overrides.items() if k not in ours}
    ct = {k: v for k, v in overrides.items() if k in ours}
    if ul.get("mode") in MODES:  # a hyp file of an earlier release: 'mode: per-object' meant ours
        ct.setdefault("coteach_mode", ul.pop("mode"))
    return ul, ct


def load_hyp(path: str | Path) -> dict[str, Any]:
    """Read a hyp yaml (Ultralytics keys and co-teaching keys together) with a clear error for a bad file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"hyp file not found: {p}")
    d = yaml.safe_load(p.read_text()) or {}
    if not isinstance(d, dict):
        raise ValueError(f"{p}: a hyp file must be a mapping of key: value, got {type(d).__name__}")
    return d
