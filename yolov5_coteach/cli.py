"""``train_coteach.py``: YOLOv5's training flags, plus the co-teaching ones (STYLE.md §8)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .config import CLASS_RATES, REFINE_GATES
from .offline import offline_env
from .resources import resolve_config

DEFAULT_HYP = "hyp.coteach.yaml"  # ours, found from any folder (resources.py)
DEFAULT_CFG = "yolov5m-anchor.yaml"  # the paper's detector


def get_args_parser() -> argparse.ArgumentParser:
    """Arguments of ``train_coteach.py`` (YOLOv5 flag names where one exists)."""
    p = argparse.ArgumentParser(description="Train two YOLO detectors on noisy labels with per-object co-teaching.")
    p.add_argument("--data", default=None, help="data yaml: a path, or a built-in name (demo.yaml, kitti.yaml, acdc.yaml, bdd100k.yaml)")
    p.add_argument("--cfg", default=None,
                   help="model yaml (default yolov5m-anchor.yaml: the paper's anchor-based YOLOv5m, from scratch; "
                        "yolov5m.yaml is Ultralytics' anchor-free YOLOv5u)")
    p.add_argument("--weights", nargs="+", default=None, metavar="PT",
                   help="initial weights: one .pt for both models (warned: identical start) or two, f then g")
    p.add_argument("--hyp", default=str(DEFAULT_HYP), help="hyp yaml (path or built-in name: hyp.coteach.yaml, hyp.base.yaml): Ultralytics and co-teaching keys")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default: the hyp file's, 300)")
    p.add_argument("--batch-size", type=int, default=None, help="total batch size (default 16)")
    p.add_argument("--imgsz", "--img-size", type=int, default=None, help="train/val image size in pixels (default 640)")
    p.add_argument("--device", default=None, help="cuda device, i.e. 0 or 0,1,2,3 or cpu")
    p.add_argument("--workers", type=int, default=None, help="dataloader workers (per rank)")
    p.add_argument("--project", default="runs/coteach", help="save to project/name (relative to the current folder)")
    p.add_argument("--name", default="exp", help="save to project/name")
    p.add_argument("--exist-ok", action="store_true", help="reuse an existing project/name")
    p.add_argument("--resume", nargs="?", const=True, default=False, help="resume from last.pt (or the latest run)")
    p.add_argument("--seed", type=int, default=None, help="global seed (g is initialised from seed + 1000)")
    p.add_argument("--optimizer", default=None, help="SGD, AdamW, ... or auto (never MuSGD for a pair)")
    p.add_argument("--no-plots", action="store_true", help="skip plots (faster; no font needed)")
    p.add_argument("--threads", type=int, default=None, help="CPU training threads (default: all cores)")
    p.add_argument("--offline", action="store_true",
                   help="no downloads, update checks or network probes (YOLO_OFFLINE=1 etc. for this process only)")
    # co-teaching
    p.add_argument("--mode", choices=("per-object", "per-image", "none", "soft"), default=None,
                   help="per-object (paper), per-image (standard co-teaching), none (plain training, one model), "
                        "soft (one model distilled from the auto labels' per-class scores)")
    p.add_argument("--select", choices=("object", "anchor"), default=None,
                   help="per-object mode: rank whole ground-truth boxes (object) or positive anchors (anchor)")
    p.add_argument("--select-loss", default=None, help="l_sel terms joined by '+': box, cls, dfl (default box+cls)")
    p.add_argument("--select-signal", choices=("hard", "weighted"), default=None,
                   help="hard: paper's 1-CIoU and hard-label BCE; weighted: Ultralytics' assigner-weighted (ablation)")
    p.add_argument("--select-combine", choices=("sum", "max-rank"), default=None,
                   help="sum: paper's lambda-weighted l_sel; max-rank: each term ranked in the batch, worst rank counts")
    p.add_argument("--object-reduce", choices=("mean", "min", "max", "sum"), default=None,
                   help="aggregation of each l_sel term over an object's anchors")
    p.add_argument("--drop-terms", choices=("all", "split"), default=None,
                   help="per-object mode: a dropped object loses all terms (paper), or box and class are judged apart")
    p.add_argument("--select-balance", choices=("none", "class", "median"), default=None,
                   help="beyond the paper: 'median' (default) ranks the mini-batch on scores divided by their class's "
                        "median; 'class' ranks each labelled class's boxes apart, so every class loses the forget rate of "
                        "its own boxes; 'none': the paper's one raw ranking over the mini-batch")
    p.add_argument("--size-strata", type=int, default=None,
                   help="beyond the paper: with --select-balance median or class, rank each box within its class "
                        "and size stratum (the train labels cut into this many equal-count strata by box size), so "
                        "the forget rate is not spent on each class's smallest boxes; default 1 (classes only)")
    p.add_argument("--drop-rule", choices=("peer", "both"), default=None,
                   help="per-object, object selection: 'peer' (paper) drops what the peer ranks worst; 'both' (beyond "
                        "the paper) drops a box only when both models rank it among the worst")
    p.add_argument("--box-gains", choices=("noisy", "ultralytics"), default=None,
                   help="anchor-free head, where --set box/dfl are not given: 'ultralytics' (default) 7.5, 1.5; 'noisy' "
                        "(beyond the paper) box 3.0, dfl 3.0: less CIoU, more distribution-focal loss, faster on noisy "
                        "boxes in short runs (25 epochs), no better from 50 epochs on")
    p.add_argument("--box-correct", type=float, default=None,
                   help="beyond the paper: move box targets toward the peer's box where it sees the object, with this "
                        "strength (0 = off, the default; 0.5 = halfway at full confidence)")
    p.add_argument("--correct-gate", choices=("conf", "agree", "agree-median", "agree-frozen"), default=None,
                   help="box correction: which boxes move: 'conf' (default) where the peer is confident in the class; "
                        "'agree' where the two models agree with each other more than with the label (loose boxes); "
                        "'agree-median' where they do so more than is usual in the batch; 'agree-frozen' where two "
                        "frozen snapshots of the pair (taken when the forget rate reaches r̂) do so, moving toward them "
                        "(a gap under agree_floor moves nothing, full strength at agree_floor + agree_margin: 0.1 and "
                        "0.1 for agree-frozen, 0.0 and 0.2 for the live gates, unless given with --set)")
    p.add_argument("--select-judges", choices=("none", "max"), default=None,
                   help="beyond the paper: 'max' ranks each object by the larger of its peer's and its peer's frozen "
                        "judge's class-centred score (judges: snapshots of both EMA models, see --judge-epoch), so a "
                        "label the live pair has learned to fit is still dropped if the judge found it costly; "
                        "default none")
    p.add_argument("--judge-epoch", type=int, default=None,
                   help="epoch whose start freezes the judges (default: when the forget rate reaches r̂)")
    p.add_argument("--select-memory", type=_conf_or_off, default=None,
                   help="beyond the paper: rank each object on the running mean of every score its peer gave it over "
                        "the run (1 = plain mean; β < 1 a moving average over ~1/(1-β) readings) instead of this "
                        "mini-batch's alone; off by default ('off' turns a hyp's value off)")
    p.add_argument("--class-correct", type=float, default=None,
                   help="beyond the paper: where both models name the same other class for a box (their best "
                        "anchor on it, probability >= --class-conf), move its class target that far toward that class "
                        "(ramped like the forget rate; 1 = relabel, the default; 0 = off, the paper)")
    p.add_argument("--class-conf", type=float, default=None,
                   help="class correction: the probability both models need for the other class (default 0.5)")
    p.add_argument("--relabel-conf", type=_conf_or_off, default=None,
                   help="beyond the paper: a box the selection drops is kept, as another class, where both models "
                        "give that same class at least this probability (wrong-class boxes); off by default")
    p.add_argument("--rebox-conf", type=_conf_or_off, default=None,
                   help="beyond the paper: a box the selection drops is kept, on the two models' mean box, where both "
                        "detect its labelled class with at least this probability and their boxes agree (loose "
                        "boxes); off by default")
    p.add_argument("--extent-iou", type=_conf_or_off, default=None,
                   help="beyond the paper: a box the selection drops keeps its box terms (its class stays ignored) "
                        "where both models detect an object of any class on it (>= --extent-conf) covering it at "
                        "this IoU (wrong-class boxes have the right extent); off by default")
    p.add_argument("--extent-conf", type=float, default=None,
                   help="--extent-iou: the confidence each model's detection needs, in any class (default 0.5)")
    p.add_argument("--extent-class", choices=("any", "other"), default=None,
                   help="--extent-iou: keep the box terms only where both models also name the same class other "
                        "than the label (other, default: wrong-class boxes) or of every confirmed extent (any)")
    p.add_argument("--extent-memory", type=_conf_or_off, default=None,
                   help="--extent-class other: keep the box terms only where the pair also named another class in "
                        "most readings of the box over the run (a running mean with this decay β, 1 = plain mean); "
                        "off by default: this mini-batch's naming alone")
    p.add_argument("--missed-conf", type=_conf_or_off, default=None,
                   help="beyond the paper: background where both models see an object above this confidence is not "
                        "taught as background (missed objects); off by default ('off' turns a hyp's value off)")
    p.add_argument("--miss-rate", type=float, default=None, metavar="M",
                   help="beyond the paper: the share of objects the labels are believed to miss (a prior, e.g. the "
                        "missed share 'python -m yolov5_coteach.convert noise-report' prints for a hand-checked "
                        "sample); the positives' class targets (anchor head: objectness) are divided by 1 - M, capped "
                        "at 1, the positive-unlabelled correction of teaching missed objects as background; also in "
                        "plain training (default: 0.15 for a per-object pair, 0 (off) in every other mode; measured: "
                        "0.15 for a pair, the share itself for one model)")
    p.add_argument("--mine-conf", type=_conf_or_off, default=None,
                   help="beyond the paper: objects both models detect above this confidence and no label covers are "
                        "added as boxes (mining missed objects; default 0.5, 'off' for the paper's method)")
    p.add_argument("--mine-pool", type=_epochs_or_off, default=None,
                   help="beyond the paper: objects both EMA models find (at --mine-conf, no label covering them) on "
                        "the unaugmented train images in this many epoch-start passes in a row join the image's labels "
                        "until a pass misses them; off by default ('off' turns a hyp's value off)")
    p.add_argument("--class-rates", choices=CLASS_RATES, default=None,
                   help="beyond the paper: 'confidence' scales each class's drops by how confidently the pair detects "
                        "the class (its median confidence in the class's labelled boxes over the most confident "
                        "class's), so a class the pair barely detects is not thinned at random; 'known' reads that "
                        "ratio as a gate (under 0.5: no drops, over 0.75: all of them); 'none' (the paper), the "
                        "default")
    p.add_argument("--mutual", type=float, default=None,
                   help="beyond the paper: mutual learning, each model's predictions pulled toward its peer's (class "
                        "scores, objectness, box-edge distributions) with this weight, ramped like the forget rate; "
                        "0 = off (the paper), the default")
    p.add_argument("--mutual-where", choices=("all", "background"), default=None,
                   help="mutual learning: pull the class scores / objectness toward the peer's at every anchor ('all', "
                        "the default) or only where this model has no positive ('background': where the label says "
                        "nothing is there); the edge distributions are pulled at the positives either way")
    p.add_argument("--rate-cap", choices=("none", "mixture"), default=None,
                   help="beyond the paper: 'mixture' caps each epoch's forget rate by the share of a separated "
                        "high-loss mode of the previous epoch's selection scores (0 without one); with "
                        "--select-memory, of the boxes' running means (growing with the modes' separation); "
                        "default: mixture with --select-memory, else none")
    p.add_argument("--noise-rate", type=float, default=None, help="estimated noise rate r_hat (paper 0.2)")
    p.add_argument("--ramp-epochs", type=int, default=None, help="T_k, forget-rate ramp (default: half the epochs)")
    p.add_argument("--drop-obj", choices=("ignore", "background", "positive"), default=None,
                   help="anchor head: a dropped positive's objectness is ignored (default), background, or positive")
    p.add_argument("--noautoanchor", action="store_true", help="anchor head: keep the config's anchors (YOLOv5's flag)")
    p.add_argument("--refine-rounds", type=int, default=0, metavar="N",
                   help="beyond the paper: after the pair's run, write its review queue back as refined labels "
                        "(yolov5_coteach.refine: relabel, rebox, add) and train a new pair on them, N times; each "
                        "round is a run of its own (NAME-refined1, ...) and costs as much as the first")
    p.add_argument("--refine-warm", type=int, choices=(0, 1), default=0,
                   help="with --refine-rounds: each new pair starts from the previous round's last.pt / last_g.pt "
                        "(f from f, g from g) instead of from scratch; the round's --epochs are then extra training")
    p.add_argument("--refine-every", type=_epochs_or_off, default=None, metavar="K",
                   help="beyond the paper: within one run, both EMA models review the given train labels every K "
                        "epochs from T_k on, and their refinement (relabel, rebox, add) is what the run trains on "
                        "until the next (in memory; refine/review_e<E>.csv per refinement); default 5, 'off' trains on "
                        "the labels as given (the paper)")
    p.add_argument("--refine-start", type=int, default=None, metavar="E",
                   help="with --refine-every: the first refinement after E epochs (default: T_k, --ramp-epochs)")
    p.add_argument("--refine-gate", choices=REFINE_GATES, default=None,
                   help="with --refine-every: which labels the refinement's box rule may move: class (the default: "
                        "only in a class where, for most of its labels, the two models agree with each other better "
                        "than with the label: a class boxed mostly loose), none (any), box (where the two models "
                        "agree with each other better than with the label), spread (labels the pair disagrees with "
                        "more than its two models disagree with each other on 90%% of the class), "
                        "persist (labels the rule also moved at the review before; one more review runs K epochs "
                        "before the first refinement)")
    p.add_argument("--refine-recall", type=_conf_or_off, default=None, metavar="R",
                   help="with --refine-every: the box rule moves a class's labels only where the pair finds at least "
                        "this share of them (a class it has not learned keeps its labels); default off")
    p.add_argument("--refine-add", type=_conf_or_off, default=None, metavar="C",
                   help="with --refine-every: an unlabelled object both models detect as one class at mean "
                        "confidence C becomes a label (default 0.6, at least review_conf; 'off' adds nothing)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="any other Ultralytics train key")
    return p


OFF = "off"  # a flag's explicit "turned off" (None means the flag was not given: the hyp's or the default value)


def _number_or_off(cast, expected: str):
    """An argparse type: a number (``cast``), or ``off`` / ``none`` (the option turned off, kept apart from "not
    given")."""

    def parse(v: str):
        if v.strip().lower() in ("off", "none"):
            return OFF
        try:
            return cast(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected} or 'off', got {v!r}") from None

    return parse


_conf_or_off = _number_or_off(float, "a confidence in (0, 1)")
_epochs_or_off = _number_or_off(int, "a number of epochs (an integer >= 1)")


def _parse_value(v: str):
    import yaml

    return yaml.safe_load(v)


def resolve_overrides(args: argparse.Namespace) -> dict:
    """Merge hyp file and flags into one dict of Ultralytics + co-teaching keys (flags win)."""
    from .config import load_hyp

    if args.resume:  # everything else comes from the checkpoint; only what Ultralytics lets a resume change
        keep = {"device": args.device, "workers": args.workers, "batch": args.batch_size, "imgsz": args.imgsz}
        return {"resume": args.resume, **{k: v for k, v in keep.items() if v is not None}}
    ov = load_hyp(resolve_config(args.hyp, "hyp")) if args.hyp else {}
    weights = args.weights or []
    if len(weights) > 2:
        raise ValueError(f"--weights takes one or two .pt files, got {len(weights)}")
    model = args.cfg or (weights[0] if weights else None) or ov.pop("model", None) or DEFAULT_CFG
    ov["model"] = model
    if weights:  # a .pt given means "start from these weights", whatever the hyp's from-scratch default says
        ov["pretrained"] = weights[0] if args.cfg else True
    if len(weights) == 2:
        ov["weights_g"] = weights[1]
    flags = {
        "data": resolve_config(args.data, "data") if args.data else None, "epochs": args.epochs, "batch": args.batch_size, "imgsz": args.imgsz,
        "device": args.device, "workers": args.workers, "project": str(Path(args.project).resolve()),
        "name": args.name, "seed": args.seed, "optimizer": args.optimizer,
        "coteach_mode": args.mode, "select": args.select, "select_loss": args.select_loss,
        "select_signal": args.select_signal, "select_combine": args.select_combine,
        "object_reduce": args.object_reduce, "noise_rate": args.noise_rate, "ramp_epochs": args.ramp_epochs,
        "cpu_threads": args.threads, "drop_obj": args.drop_obj, "drop_terms": args.drop_terms,
        "missed_conf": args.missed_conf, "miss_rate": args.miss_rate, "box_correct": args.box_correct,
        "class_correct": args.class_correct, "class_conf": args.class_conf, "rate_cap": args.rate_cap,
        "relabel_conf": args.relabel_conf, "rebox_conf": args.rebox_conf,
        "extent_iou": args.extent_iou, "extent_conf": args.extent_conf,
        "extent_class": args.extent_class, "extent_memory": args.extent_memory,
        "select_balance": args.select_balance, "size_strata": args.size_strata, "mine_conf": args.mine_conf,
        "mine_pool": args.mine_pool,
        "drop_rule": args.drop_rule, "box_gains": args.box_gains, "correct_gate": args.correct_gate,
        "select_judges": args.select_judges, "judge_epoch": args.judge_epoch, "select_memory": args.select_memory,
        "mutual": args.mutual, "mutual_where": args.mutual_where, "class_rates": args.class_rates,
        "refine_every": args.refine_every, "refine_start": args.refine_start, "refine_gate": args.refine_gate,
        "refine_recall": args.refine_recall, "refine_add": args.refine_add,
    }
    ov.update({k: v for k, v in flags.items() if v is not None})
    ov.update({k: None for k in ("missed_conf", "mine_conf", "mine_pool", "select_memory", "relabel_conf",
                                 "rebox_conf", "extent_iou", "extent_memory", "refine_every", "refine_recall",
                                 "refine_add")
               if flags[k] == OFF})  # 'off' beats a hyp's value
    if args.exist_ok:
        ov["exist_ok"] = True
    if args.no_plots:
        ov["plots"] = False
    if args.noautoanchor:
        ov["autoanchor"] = False
    for kv in args.set:
        if "=" not in kv:
            raise ValueError(f"--set expects KEY=VALUE, got {kv!r}")
        k, v = kv.split("=", 1)
        ov[k] = _parse_value(v)
    return ov  # ramp_epochs unset -> the trainer's one default, half of the epochs (CoTeachConfig.resolve_ramp)


class SettingsError(ValueError):
    """A setting a run cannot start with: a co-teaching key's value, an unknown key or an Ultralytics value of the
    wrong type. ``train-coteach`` prints it as one line; it is raised before any model or dataset is built."""


def check_settings(overrides: dict) -> None:
    """Check every key of a run's merged settings before anything is built, so that a typo in a flag, a hyp file or
    ``--set`` ends at once with a message naming the key, not in a traceback from inside the trainer.

    The co-teaching keys go through ``CoTeachConfig``'s own validation, the rest through Ultralytics' (``get_cfg``,
    ``compat.check_ultralytics_args``). A key that is neither is reported with the near names of both families. A
    resumed run takes its settings from the checkpoint, which the trainer checks.
    """
    import difflib

    from .compat import DEFAULT_CFG_KEYS, UltralyticsArgsError, check_ultralytics_args
    from .config import CoTeachConfig, split_overrides

    if overrides.get("resume"):
        return
    ul, ct = split_overrides(dict(overrides))
    try:
        check_ultralytics_args(ul)
    except UltralyticsArgsError as e:
        if not e.unknown:
            raise SettingsError(str(e)) from None
        known = sorted(CoTeachConfig.keys() | set(DEFAULT_CFG_KEYS))
        lines = [f"'{k}' is neither an Ultralytics argument nor a co-teaching key"
                 + (f" (similar keys: {', '.join(near)})" if (near := difflib.get_close_matches(k, known, n=3)) else "")
                 for k in e.unknown]
        raise SettingsError("; ".join(lines)) from None
    try:
        CoTeachConfig.from_dict(ct)
    except (TypeError, ValueError) as e:
        raise SettingsError(str(e)) from None


def summary(trainer) -> dict:
    """Final metrics of both models, as printed at the end of a run."""
    out = {"f": dict(trainer.metrics or {}), "save_dir": str(trainer.save_dir), "best": str(trainer.best)}
    if getattr(trainer, "metrics_g", None):
        out["g"] = dict(trainer.metrics_g)
        out["best_g"] = str(trainer.best_g)
    return out


def refine_round(trainer, overrides: dict, r: int, base: str, warm: bool = False):
    """Round ``r`` of ``--refine-rounds``: the finished run's review queue written back as labels (under its save
    dir, ``refined/``), and a new pair trained on them with the same settings as ``{base}-refined{r}`` (``base``:
    the first round's folder name). ``warm``: the new pair starts from the finished pair's ``last.pt`` (f) and
    ``last_g.pt`` (g), each model from itself, so the two stay as different as they have become."""
    from .refine import refine_run
    from .trainer import CoTeachTrainer, latest_review

    review = Path(trainer.save_dir) / "review.csv"
    if not review.is_file():
        raise FileNotFoundError(f"--refine-rounds: {review} was not written (review: false, or the review failed)")
    cfg = trainer.coteach.refine_config()  # the run's gates, as its in-run refinement uses them
    before = latest_review(Path(trainer.save_dir) / "refine")  # persist: the last in-run review is the one before
    y, counts = refine_run(review, Path(trainer.save_dir) / "refined", cfg, data=trainer.data,
                           previous=before if cfg.rebox_gate == "persist" else None)
    print(f"refined labels ({', '.join(f'{k} {v}' for k, v in counts.items())}): {y}")
    ov = {**overrides, "data": str(y), "name": f"{base}-refined{r}"}
    if warm:
        for p in (trainer.last, trainer.last_g):
            if not Path(p).is_file():
                raise FileNotFoundError(f"--refine-warm: {p} was not written by the finished round")
        if str(ov.get("model", "")).endswith(".pt"):
            ov["model"] = str(trainer.last)
            ov["pretrained"] = True
        else:  # built from the cfg, the weights loaded into it (as --cfg with --weights)
            ov["pretrained"] = str(trainer.last)
        ov["weights_g"] = str(trainer.last_g)
    nxt = CoTeachTrainer(overrides=ov)
    nxt.train()
    return nxt


def main(args: argparse.Namespace):
    """Train and print both models' final mAP. Returns the trainer (the last round's with ``--refine-rounds``; its
    ``rounds`` holds every round's :func:`summary`)."""
    if not args.data and not args.resume:
        raise SystemExit("train_coteach.py: --data is required (or --resume a run)")
    if args.offline:
        offline_env()
    from .trainer import CoTeachTrainer

    rounds = int(getattr(args, "refine_rounds", 0) or 0)
    try:
        ov = resolve_overrides(args)
    except ValueError as e:  # --weights, --set (a hyp file that is not a mapping)
        raise SettingsError(str(e)) from None
    if rounds < 0:
        raise SettingsError(f"--refine-rounds must be >= 0, got {rounds}")
    # checked before the first round trains, not after it: a plain run has no review queue to refine from
    if rounds and (args.resume or ov.get("coteach_mode", "per-object") in ("none", "soft")
                   or ov.get("review") is False):
        raise SettingsError("--refine-rounds needs a co-teaching pair with its review queue (a per-object or "
                            "per-image run, review on) and a fresh run: resume a round's own last.pt without it")
    check_settings(ov)
    trainer = CoTeachTrainer(overrides=ov)
    trainer.train()
    first = Path(trainer.save_dir).name
    history = [summary(trainer)]
    for r in range(1, rounds + 1):
        trainer = refine_round(trainer, ov, r, first, warm=bool(getattr(args, "refine_warm", 0)))
        history.append(summary(trainer))
    trainer.rounds = history  # every round's summary, first to last (one entry without --refine-rounds)
    s = history[-1]
    for role in ("f", "g"):
        if role in s:
            m = s[role]
            print(f"model {role}: mAP50 {m.get('metrics/mAP50(B)', float('nan')):.4f}  "
                  f"mAP50-95 {m.get('metrics/mAP50-95(B)', float('nan')):.4f}  ({s['best' if role == 'f' else 'best_g']})")
    return trainer


def cli(argv=None):
    """Console-script entry point: a missing dataset or config, or a bad setting, ends with its message, not a
    traceback."""
    from .convert.common import DatasetNotFoundError

    try:
        main(get_args_parser().parse_args(argv))
    except SettingsError as e:
        raise SystemExit(f"train-coteach: error: {e}") from None
    except Exception as e:  # noqa: BLE001 - only the user-facing kinds below are turned into a message
        err = e
        while err is not None and not isinstance(err, DatasetNotFoundError):
            err = err.__cause__
        if err is None and not isinstance(e, FileNotFoundError):
            raise
        raise SystemExit(f"train-coteach: error: {err or e}") from None
