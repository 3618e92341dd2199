"""``CoTeachTrainer``: Ultralytics' ``DetectionTrainer`` training a model pair with co-teaching.

The upstream loop is kept; the pair (``pair.CoTeachPair``) is ``trainer.model`` so one optimizer, LR schedule,
warmup, GradScaler and EMA serve both models. Overrides, each calling ``super()`` where upstream allows it:
model set-up (build g), attributes, optimizer choice, per-model gradient clipping, validation of both models,
checkpoints of both (each loadable alone with ``YOLO()``), resume and NaN recovery of both.
"""

from __future__ import annotations

import io
import os
from copy import copy, deepcopy
from datetime import datetime
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .compat import (
    DEFAULT_CFG,
    LOGGER,
    RANK,
    DetectionTrainer,
    DetectionValidator,
    __version__,
    convert_optimizer_state_dict_to_fp16,
    global_rng_kept,
    is_end2end_head,
    letterbox_to_original,
    load_checkpoint,
    train_split_loader,
    unwrap_model,
    xywh2xyxy,
    xyxy2xywh,
)
from .config import CoTeachConfig, split_overrides
from .anchor.upstream import is_upstream_checkpoint, load_upstream_checkpoint
from .ignore_regions import IgnoreRegionDataset, points_in_regions, split_ignore_rows
from .memory import split_box_ids, trainer_memory
from .soft import SoftLabelDataset, split_soft_scores
from .resources import find_config
from .refine import (RefineConfig, offsets_by_name, rebox_candidates, refine_due, refine_with_sources,
                     review_gate_floors, review_size_offsets)
from .review import build_review, image_key
from .instrument import NoiseProbe, find_noise_log, selection_quality
from .pair import CoTeachPair, models_identical
from .distributed import from_rank0, world_size
from .schedule import MEMORY_SEPARATION, forget_rate, mixture_cap, mixture_separation, separation_cap
from .selection import size_edges

def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``, so a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk or a kill leaves no partial file behind; the old one stays
        raise


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint dict, with an error naming the file when it is unreadable (truncated, corrupt, not torch)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - torch raises several kinds for a damaged file
        raise ValueError(f"{p}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict):
        raise ValueError(f"{p}: not an Ultralytics/co-teaching checkpoint (a {type(ckpt).__name__}, not a dict)")
    return ckpt


def _read_coteach_from_ckpt(resume) -> dict | None:
    """Co-teaching settings stored in a resume checkpoint; a clear error for a file that cannot be resumed."""
    from ultralytics.utils.files import get_latest_run

    p = Path(resume) if isinstance(resume, (str, Path)) and Path(resume).exists() else None
    if p is None:
        if isinstance(resume, (str, Path)):
            raise FileNotFoundError(f"resume checkpoint not found: {resume}")
        p = Path(get_latest_run() or "")
        if not p.is_file():
            raise FileNotFoundError("resume: no last.pt found under the runs folder; pass --resume path/to/last.pt")
    ckpt = read_checkpoint(p)
    ct = dict(ckpt.get("coteach") or {})
    role = ct.pop("role", None)
    if not ct:
        raise ValueError(
            f"{p}: not a co-teaching checkpoint (no 'coteach' settings): it was not written by train_coteach.py. "
            f"To start a pair from its weights, use --weights {p}"
        )
    if role == "g" or ckpt.get("optimizer") is None or ckpt.get("epoch", -1) < 0:
        raise ValueError(
            f"{p}: not resumable (a finished or single-model file: role {role!r}, epoch {ckpt.get('epoch')}); "
            f"resume from the run's weights/last.pt"
        )
    unknown = CoTeachConfig.unknown_keys(ct)
    if unknown:  # written by another version of this package: its settings cannot be honoured here
        raise ValueError(
            f"{p}: written with co-teaching keys this version of yolov5_coteach does not know ({', '.join(unknown)}; "
            f"saved values {', '.join(f'{k}={ct[k]!r}' for k in unknown)}): resume it with the version that wrote it, "
            f"or start a new run from its weights (--weights {p})"
        )
    # written before session 58 (no missed-object prior then): resumed as it was trained, not with today's pair default
    ct.setdefault("miss_rate", 0.0)
    return ct


def load_weights(path: str | Path) -> nn.Module:
    """The model of a ``.pt``: Ultralytics' or ours (``load_checkpoint``), or an original YOLOv5 release checkpoint."""
    if is_upstream_checkpoint(path):
        return load_upstream_checkpoint(path)
    return load_checkpoint(path)[0]


def peer_from_checkpoint(path: str | Path):
    """Model g stored inside one of our checkpoints (``ema_g``), as float32, or None for any other file."""
    if not str(path).endswith(".pt") or not Path(path).is_file() or is_upstream_checkpoint(path):
        return None
    g = read_checkpoint(path).get("ema_g")
    return None if g is None else g.float()


class CoTeachValidator(DetectionValidator):
    """``DetectionValidator`` that validates one model of the pair (its ``get_model`` hook picks it)."""

    def __init__(self, *args, role: str = "model_f", **kwargs):
        """Same arguments as ``DetectionValidator`` plus ``role`` (``model_f`` or ``model_g``)."""
        super().__init__(*args, **kwargs)
        self.role = role

    def get_model(self, model, trainer=None):
        """Return the chosen EMA model of the pair during training; upstream behaviour otherwise."""
        if trainer is not None:
            ema = trainer.ema.ema
            return getattr(ema, self.role) if isinstance(ema, CoTeachPair) else ema
        return super().get_model(model, trainer)


class CoTeachTrainer(DetectionTrainer):
    """Train two detectors with per-object co-teaching (or per-image co-teaching, or plainly: ``mode``).

    Args:
        cfg: Ultralytics default config.
        overrides (dict): Ultralytics keys and co-teaching keys together (``CoTeachConfig`` fields such as
            ``mode``, ``select``, ``noise_rate``, ``ramp_epochs``); ours are split off and never reach Ultralytics.
        _callbacks (dict, optional): Ultralytics callbacks.
        coteach (CoTeachConfig | dict, optional): Co-teaching settings (keys in ``overrides`` win; a config object's
            values filled in for unset keys, ``CoTeachConfig.given``, are resolved again for the merged settings).

    Outputs in ``save_dir``: ``args.yaml`` and ``coteach.yaml`` (resolved settings), ``results.csv`` (both
    models' losses and metrics, ``rate`` and the kept shares ``keep_f``/``keep_g``), ``weights/{best,last}.pt``
    (model f, plus g inside for resume) and ``weights/{best,last}_g.pt`` (model g alone).

    Examples:
        >>> trainer = CoTeachTrainer(overrides={"model": "yolov5n.yaml", "data": "data/demo.yaml", "epochs": 3})
        >>> trainer.train()
        >>> YOLO(trainer.best).val(data="data/demo.yaml")
    """

    def __init__(self, cfg=DEFAULT_CFG, overrides: dict | None = None, _callbacks=None, coteach=None):
        """Split co-teaching keys off, validate them, and initialise the upstream trainer."""
        ul, ct = split_overrides(dict(overrides or {}))
        if coteach is not None:
            ct = {**(coteach.given() if isinstance(coteach, CoTeachConfig) else dict(coteach)), **ct}
        if ul.get("resume"):
            saved = _read_coteach_from_ckpt(ul["resume"])
            if saved is not None:
                changed = sorted(k for k, v in ct.items() if k in saved and saved[k] != v)
                if changed:
                    LOGGER.warning(f"Resume ignores co-teaching keys {changed}, using the checkpoint's values.")
                ct = saved
        self.coteach = CoTeachConfig.from_dict(ct)
        if not ul.get("resume"):
            # each head's own gains unless given: the anchor head's are the paper's (λ_box 0.05, λ_cls 0.3; λ_obj is
            # the key 'obj'), the anchor-free head's Ultralytics' own unless box_gains is 'noisy' (issue 12, every
            # mode); DDP workers and resumed runs already carry the resolved values
            anchor = is_anchor_model(ul.get("model"))
            gains = ANCHOR_GAINS if anchor else NOISY_LABEL_GAINS if self.coteach.box_gains == "noisy" else {}
            for k, v in gains.items():
                ul.setdefault(k, v)
        if isinstance(ul.get("data"), str) and (ours := find_config(ul["data"], "data")) is not None:
            if Path(ul["data"]).name == ul["data"]:  # a bare name of ours (demo.yaml, kitti.yaml): from any folder
                ul["data"] = str(ours)
        if ul.get("compile"):
            LOGGER.warning("compile is not supported for a model pair and is disabled.")
        ul["compile"] = False
        super().__init__(cfg, ul, _callbacks)
        self.args.compile = False
        self.coteach.resolve_ramp(self.args.epochs)  # the one default for every entry point: half of the epochs
        if self.device.type == "cpu":
            # Ultralytics' select_device sets min(8, cores - 1) threads, i.e. 1 on a 2-core machine; measured on the
            # demo (2 cores, 2 loader workers): 26.9 s/epoch with 1 thread, 16.3 s with 2.
            torch.set_num_threads(self.coteach.cpu_threads or os.cpu_count() or 1)
        self.best_fitness_g = self.fitness_g = None
        self.validator_g = None
        # mine_pool: each image's candidates and streaks, the unaugmented loader, the boxes pooled this epoch
        self._pool, self._pool_loader, self.pooled = None, None, 0
        self._refined = None  # refine_every: the labels the run trains on now (im_file → (rows, sources)), or None
        self.last_g, self.best_g = self.wdir / "last_g.pt", self.wdir / "best_g.pt"
        if RANK in {-1, 0}:
            from ultralytics.utils import YAML

            YAML.save(self.save_dir / "coteach.yaml", self.coteach.to_dict())
        self.add_callback("on_train_epoch_start", _update_forget_rate)

    @property
    def has_peer(self) -> bool:
        """True unless training one model plainly (mode ``none``)."""
        return self.coteach.coteach_mode not in ("none", "soft")

    # ---- model ---------------------------------------------------------------------------------------------
    def setup_model(self):
        """Build (or restore) f as upstream does, then g, and wrap both in a ``CoTeachPair``."""
        if isinstance(self.model, CoTeachPair):  # DDP worker (gets only args + the pickled pair) or pre-built pair
            self.coteach = CoTeachConfig.from_dict(self.model.coteach)  # the pair carries the co-teaching settings
            return None
        if not isinstance(self.model, nn.Module) and not self.resume and is_upstream_checkpoint(self.model):
            # an original ultralytics/yolov5 release checkpoint: upstream's classes are mapped while loading
            src = load_weights(self.model)
            self.model = self.get_model(cfg=deepcopy(src.yaml), weights=src, verbose=RANK == -1)
        ckpt = super().setup_model()
        model_f = self.model
        if is_end2end_head(model_f):
            raise NotImplementedError(
                "co-teaching does not support end-to-end heads (YOLO26, YOLOv10); use e.g. yolov5n.yaml or yolov8n.yaml"
            )
        model_g = self._build_model_g(model_f, ckpt) if self.has_peer else None
        self.model = CoTeachPair(model_f, model_g, self.coteach)
        return ckpt

    def get_model(self, cfg=None, weights=None, verbose=True):
        """Upstream's model, or the anchor-based YOLOv5 (``yolov5{n,s,m,l,x}-anchor.yaml``, or a config with anchors)."""
        from .anchor import AnchorDetectionModel, is_anchor_cfg

        if not is_anchor_cfg(cfg if cfg is not None else self.args.model):
            return super().get_model(cfg, weights, verbose)
        model = AnchorDetectionModel(cfg if cfg is not None else self.args.model, nc=self.data["nc"],
                                     ch=self.data["channels"], verbose=verbose and RANK == -1)
        model = self.set_model_names_for_load(model)
        if weights:
            model.load(weights)
        return model

    def _build_model_g(self, model_f, ckpt):
        verbose = False
        cfg = deepcopy(model_f.yaml)
        if self.resume and ckpt and ckpt.get("ema_g") is not None:
            return self.get_model(cfg=cfg, weights=ckpt["ema_g"], verbose=verbose)
        if self.coteach.weights_g:
            weights_g = load_weights(self.coteach.weights_g)
            model_g = self.get_model(cfg=deepcopy(weights_g.yaml), weights=weights_g, verbose=verbose)
        else:
            # A different, reproducible random initialisation: the RNG is forked so f's stream is untouched.
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(self.args.seed) + 1000)
                weights = None
                if str(self.args.model).endswith(".pt") and self.args.pretrained is not False:
                    # one of our checkpoints carries its own g: fine-tune the pair, not two copies of f
                    weights = peer_from_checkpoint(self.args.model) or load_weights(self.args.model)
                model_g = self.get_model(cfg=cfg, weights=weights, verbose=verbose)
        if models_identical(model_f, model_g):
            LOGGER.warning(
                "co-teaching: models f and g start with identical weights, so their selections coincide and "
                "co-teaching degenerates to self-paced training. Pass a second checkpoint (--weights A.pt B.pt) "
                "or train from a model yaml (--cfg) for different initialisations."
            )
        return model_g

    def set_model_attributes(self):
        """Set ``nc``, ``names`` and ``args`` on the pair and on both models (each model's loss reads its own)."""
        pair = unwrap_model(self.model)
        pair.set_attrs(nc=self.data["nc"], names=self.data["names"], args=self.args)
        if self.has_anchor_head:
            c = self.coteach
            pair.set_attrs(anchor_hyp={"obj": c.obj, "anchor_t": c.anchor_t, "drop_obj": c.drop_obj})

    @property
    def has_anchor_head(self) -> bool:
        """True when the pair is the anchor-based YOLOv5 (``yolov5*-anchor.yaml``)."""
        return hasattr(unwrap_model(self.model).model_f.model[-1], "anchor_wh")

    def _autoanchor(self) -> None:
        """Upstream AutoAnchor on f's head, then the same anchors in g and both EMAs (never on resume)."""
        from .anchor.autoanchor import check_anchors

        pair = unwrap_model(self.model)
        res = check_anchors(pair.model_f.model[-1], self.train_loader.dataset.labels, self.args.imgsz,
                            thr=self.coteach.anchor_t, refit=self.coteach.autoanchor, seed=int(self.args.seed))
        self.autoanchor_result = res
        if res["changed"]:
            src = pair.model_f.model[-1].anchor_wh
            heads = [m.model[-1] for m in pair.models[1:]] + [m.model[-1] for m in self.ema.ema.models]
            for h in heads:
                h.anchor_wh.copy_(src)
                h.grid = [torch.empty(0) for _ in range(h.nl)]

    def set_class_weights(self):
        """Compute class weights upstream's way and give them to both models."""
        super().set_class_weights()
        pair = unwrap_model(self.model)
        if getattr(pair, "class_weights", None) is not None:
            pair.set_attrs(class_weights=pair.class_weights)

    def build_optimizer(self, model, name="auto", lr=0.001, momentum=0.9, decay=1e-5, iterations=1e5):
        """Upstream optimizer over both models' parameters, never MuSGD (it reads ``model.model[-1]``)."""
        if str(name).lower() == "musgd":
            raise ValueError("optimizer=MuSGD is not supported for a model pair; use SGD, AdamW or auto")
        if str(name).lower() == "auto" and iterations > 10000:
            # upstream 'auto' would pick MuSGD(lr=0.01, momentum=0.9) here; SGD with the same settings instead
            LOGGER.info("optimizer: 'auto' -> SGD(lr=0.01, momentum=0.9) for the model pair (MuSGD unsupported)")
            name, lr, momentum = "SGD", 0.01, 0.9
            self.args.optimizer, self.args.lr0 = name, lr
            self.args.warmup_bias_lr = 0.0
        return super().build_optimizer(model, name, lr, momentum, decay, iterations)

    def optimizer_step(self):
        """Upstream step (8.4.190) but gradients clipped per model, so one model's spike cannot shrink the other's."""
        self.scaler.unscale_(self.optimizer)
        for m in unwrap_model(self.model).models:
            torch.nn.utils.clip_grad_norm_(m.parameters(), max_norm=10.0)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad()
        if self.ema:
            self.ema.update(self.model)

    # ---- data ----------------------------------------------------------------------------------------------
    def build_dataset(self, img_path, mode="train", batch=None):
        """Upstream's dataset; for training, one that also carries the images' ignore regions (``ignore_regions``)."""
        ds = super().build_dataset(img_path, mode, batch)
        if mode == "train":
            if self.coteach.coteach_mode == "soft":  # the auto labels with their scores (soft.py)
                ds = SoftLabelDataset.from_dataset(ds, soft_min_score=float(self.coteach.soft_min_score))
                if not isinstance(ds, SoftLabelDataset):
                    raise ValueError(f"--mode soft needs a detection dataset, got {type(ds).__name__}")
            else:
                ds = IgnoreRegionDataset.from_dataset(ds)
                if self.uses_memory:
                    key = "select_memory" if self.coteach.select_memory is not None else "extent_memory"
                    if not isinstance(ds, IgnoreRegionDataset):
                        raise ValueError(f"{key} needs a detection dataset, got {type(ds).__name__}")
                    LOGGER.info(f"co-teaching: {key.replace('_', ' ')} over {ds.enable_box_ids()} train boxes "
                                f"(decay {getattr(self.coteach, key)})")
        return ds

    @property
    def uses_memory(self) -> bool:
        """Whether training batches carry box ids for a per-box memory (``select_memory`` or ``extent_memory``;
        pairs, per-object)."""
        return self.has_peer and self.coteach.coteach_mode == "per-object" and (
            self.coteach.select_memory is not None or self.coteach.extent_memory is not None)

    def preprocess_batch(self, batch: dict) -> dict:
        """Upstream's preprocessing, then the ignore regions leave the targets (``batch["ignore_bboxes"]``) and, in
        soft mode, the teacher's scores leave the class column (``batch["soft_scores"]``); with ``select_memory`` the box
        ids leave it (``batch["box_id"]``)."""
        batch = split_ignore_rows(super().preprocess_batch(batch))
        if self.uses_memory and batch["cls"].ndim == 2 and batch["cls"].shape[1] == 2:  # train batches only (not
            batch = split_box_ids(batch)  # the probe's or the review's, built in val mode)
        if self.coteach.coteach_mode == "soft":
            batch = split_soft_scores(batch, len(self.data["names"]))
        return batch

    # ---- validation ----------------------------------------------------------------------------------------
    def get_validator(self):
        """Validators for f and (unless mode ``none``) g; g's plots go to ``save_dir/g``."""
        if self.has_peer:
            self.validator_g = CoTeachValidator(
                self.test_loader, save_dir=self.save_dir / "g", args=copy(self.args), _callbacks=self.callbacks,
                role="model_g",
            )
        return CoTeachValidator(
            self.test_loader, save_dir=self.save_dir, args=copy(self.args), _callbacks=self.callbacks, role="model_f"
        )

    def _set_size_edges(self) -> None:
        """``size_strata``: cut the train labels into equal-count size strata (``selection.size_edges``) and give the
        edges to the pair, whose criterion ranks each box within its (class, size stratum)."""
        labels = getattr(self.train_loader.dataset, "labels", None) or []
        wh = [np.asarray(lb["bboxes"], dtype=np.float32).reshape(-1, 4)[:, 2:4] for lb in labels]
        wh = torch.from_numpy(np.concatenate(wh)) if wh else torch.zeros(0, 2)
        edges = size_edges(wh, self.coteach.size_strata)
        pair = unwrap_model(self.model)
        pair.size_edges = edges
        if getattr(pair, "criterion", None) is not None:
            pair.criterion.size_edges = edges
        LOGGER.info(f"co-teaching: {self.coteach.size_strata} size strata per class, cut at box side "
                    f"{', '.join(f'{float(e):.3f}' for e in edges)} of the image ({len(wh)} train boxes)")

    def _setup_train(self):
        """Upstream set-up; then g's metric columns exist from the first row of ``results.csv``."""
        if self.coteach.mine_pool is not None and self.has_peer and world_size() > 1:  # before any epoch runs
            raise ValueError("coteach key 'mine_pool' is not supported with several GPUs (DDP) yet; use mine_pool: null")
        super()._setup_train()
        if self.coteach.mine_pool is not None and self.has_peer and not isinstance(self.train_loader.dataset,
                                                                                    IgnoreRegionDataset):
            raise ValueError("coteach key 'mine_pool' needs a detection dataset, got "
                             f"{type(self.train_loader.dataset).__name__}")
        if (self.coteach.refine_every is not None and self.has_peer
                and not isinstance(self.train_loader.dataset, IgnoreRegionDataset)):
            raise ValueError("coteach key 'refine_every' needs a detection dataset, got "
                             f"{type(self.train_loader.dataset).__name__}")
        if self._refined is not None:  # resumed: train on the refined labels last.pt carries until the next refinement
            give_refined(self, self._refined)
        if self.coteach.size_strata > 1 and self.has_peer:  # the same edges for every batch, rank and the review
            self._set_size_edges()
        self.autoanchor_result = None
        if self.has_anchor_head and not self.resume:
            self._autoanchor()
        self.noise_probe = None
        if RANK in {-1, 0} and self.validator_g is not None:
            self.metrics = self._merge_metrics(self.metrics, dict(self.metrics))
            log = self.coteach.noise_log
            path = find_noise_log(self.data["train"]) if log == "auto" else (None if log == "none" else Path(log))
            if path is not None:
                if not path.is_file():
                    raise FileNotFoundError(f"coteach key 'noise_log': {path} not found")
                LOGGER.info(f"co-teaching: noise probe on, scoring the selection against {path}")
                self.noise_probe = NoiseProbe(self, path)
                keys = list(selection_quality(np.zeros(2), ["clean", "halluc"], 0.5))
                keys.append("auroc_" + ("weighted" if self.coteach.select_signal == "hard" else "hard"))
                self.metrics.update({f"noise/{k}_{r}": 0.0 for r in ("f", "g") for k in keys})
                if self.coteach.mine_pool is not None:
                    self.metrics.update({f"noise/pool_{k}": 0.0 for k in ("boxes", "precision", "recall")})

    def _merge_metrics(self, mf: dict, mg: dict) -> dict:
        """f's metrics as upstream names them, then g's as ``metrics_g/...`` and ``val/g_...``."""
        out = {k: v for k, v in mf.items() if not k.startswith(("val/g_", "val/keep_"))}
        for k, v in mg.items():
            if k.startswith("metrics/"):
                out["metrics_g/" + k[len("metrics/"):]] = v
            elif k.startswith("val/") and not k.startswith(("val/g_", "val/keep_")):
                out["val/g_" + k[len("val/"):]] = v
        return out

    def validate(self):
        """Validate f (upstream: decides ``best.pt`` and early stopping), then g (decides ``best_g.pt``)."""
        metrics, fitness = super().validate()
        if self.validator_g is None:
            return metrics, fitness
        with global_rng_kept():  # g's pass, which plain training does not make: the augmentation stream stays as it was
            mg = self.validator_g(self)
        if metrics is None or mg is None:
            return metrics, fitness
        self.fitness_g = mg.pop("fitness", None)
        if self.fitness_g is not None and (self.best_fitness_g is None or self.best_fitness_g < self.fitness_g):
            self.best_fitness_g = self.fitness_g
        metrics = self._merge_metrics(metrics, mg)
        if getattr(self, "noise_probe", None) is not None:
            metrics.update(self.noise_probe(self, self.coteach.noise_rate))
        return metrics, fitness

    def label_loss_items(self, loss_items=None, prefix="train"):
        """Upstream labels; ``rate`` (the forget rate) is added to the training columns."""
        out = super().label_loss_items(loss_items, prefix)
        if loss_items is not None and prefix == "train" and self.has_peer:
            out[f"{prefix}/rate"] = round(float(unwrap_model(self.model).rate), 5)
            if self.coteach.rate_cap != "none":
                out[f"{prefix}/rate_cap"] = round(float(getattr(self, "rate_cap", 0.0)), 5)
                if self.coteach.select_memory is not None:  # how far apart the memory's two modes are (Ashman's D)
                    out[f"{prefix}/separation"] = round(float(getattr(self, "memory_separation", 0.0)), 4)
            if self.coteach.class_rates != "none":  # each class's share of its drops this epoch (class_rates)
                for i, v in enumerate(getattr(self, "class_scales", None) or [1.0] * int(self.data.get("nc", 0))):
                    out[f"{prefix}/share{i}"] = round(float(v), 4)
            if self.coteach.mine_conf is not None:  # boxes mined so far this epoch
                out[f"{prefix}/mined"] = int(getattr(unwrap_model(self.model).criterion, "mined", 0))
            if self.coteach.mine_pool is not None:  # pooled mined boxes in the train labels this epoch
                out[f"{prefix}/pooled"] = int(self.pooled)
            if self.coteach.relabel_conf is not None:  # dropped boxes kept under another class so far this epoch
                out[f"{prefix}/relabelled"] = int(getattr(unwrap_model(self.model).criterion, "relabelled", 0))
            if self.coteach.rebox_conf is not None:  # dropped boxes kept on the pair's box so far this epoch
                out[f"{prefix}/reboxed"] = int(getattr(unwrap_model(self.model).criterion, "reboxed", 0))
            if self.coteach.extent_iou is not None:  # dropped boxes whose box terms were kept so far this epoch
                out[f"{prefix}/extents_kept"] = int(getattr(unwrap_model(self.model).criterion, "extents_kept", 0))
            if self.coteach.class_correct > 0:  # box targets moved to the class both models name, so far this epoch
                crit = unwrap_model(self.model).criterion
                out[f"{prefix}/class_corrected"] = int(getattr(crit, "class_corrected", 0))
            if self.coteach.box_correct > 0:  # mean share of the batches' objects whose box target moved this epoch
                crit = unwrap_model(self.model).criterion
                out[f"{prefix}/moved"] = round(crit.moved_sum / crit.moved_n, 5) if crit.moved_n else 0.0
        return out

    def final_eval(self):
        """Final validation of ``best_g.pt`` (g), then upstream's of ``best.pt`` (f); its ``on_fit_epoch_end`` sees both."""
        self._final_metrics_g = None
        if self.validator_g is not None and self.best_g.exists() and RANK in {-1, 0}:
            LOGGER.info(f"\nValidating {self.best_g}...")
            self.validator_g.args.plots = self.args.plots
            self.validator_g.args.compile = False
            self.metrics_g = self.validator_g(model=self.best_g)
            self.metrics_g.pop("fitness", None)
            self._final_metrics_g = self.metrics_g
        super().final_eval()
        self._final_metrics_g = None
        if self.has_peer and self.coteach.review and RANK in {-1, 0} and self.ema is not None:
            try:  # the run's weights are saved already: a failure here only costs the queue, never the run
                path = build_review(self, conf=float(self.coteach.review_conf))
                LOGGER.info(f"review queue: {path} (python -m yolov5_coteach.review {path} renders the worst)")
            except Exception as e:  # noqa: BLE001
                LOGGER.warning(f"review queue not written: {type(e).__name__}: {e}")

    def run_callbacks(self, event: str):
        """Upstream callbacks; the final ``on_fit_epoch_end`` gets g's final metrics next to f's (loggers log both)."""
        if event == "on_fit_epoch_end" and getattr(self, "_final_metrics_g", None):
            self.metrics = self._merge_metrics(self.metrics, self._final_metrics_g)
        super().run_callbacks(event)

    def plot_metrics(self):
        """``results.png`` with f and g on shared axes, the forget rate and kept shares, and the noise probe."""
        from .plots import plot_pair_results

        self.on_plot(plot_pair_results(self.csv))

    # ---- checkpoints ---------------------------------------------------------------------------------------
    @staticmethod
    def _snapshot(model: nn.Module) -> nn.Module:
        m = deepcopy(model).half().to(memory_format=torch.contiguous_format)
        m.criterion = None
        for v in m.state_dict().values():
            if isinstance(v, torch.Tensor) and v.is_floating_point():
                torch.nan_to_num_(v)
        return m

    def save_model(self):
        """Checkpoints of both models; a failed write (full disk, lost mount) is reported and training goes on.

        The previous files stay intact (each write is atomic), so a later epoch or ``--resume`` still has them.
        """
        try:
            return self._save_pair()
        except OSError as e:
            LOGGER.error(
                f"co-teaching: could not write checkpoints to {self.wdir} ({type(e).__name__}: {e}); the previous "
                f"{self.last.name} is kept and the next epoch tries again"
            )
            return False

    def _save_pair(self):
        """Write ``last.pt``/``best.pt`` (f; g inside as ``ema_g`` for resume) and ``last_g.pt``/``best_g.pt``.

        Mirrors ``BaseTrainer.save_model`` of ultralytics 8.4.190 (EMA NaN resync, fp16 snapshot, same keys), but
        stores each model of the pair as a plain ``DetectionModel`` so ``YOLO(path)`` loads it, and writes every
        file atomically.
        """
        pair = self.ema.ema
        if not all(torch.isfinite(v).all() for v in pair.state_dict().values() if isinstance(v, torch.Tensor)):
            live = unwrap_model(self.model).state_dict()
            for k, v in pair.state_dict().items():
                if isinstance(v, torch.Tensor) and not torch.isfinite(v).all() and torch.isfinite(live[k]).all():
                    v.copy_(live[k])
        f = self._snapshot(pair.model_f)
        g = self._snapshot(pair.model_g) if pair.model_g is not None else None
        common = {
            "date": datetime.now().astimezone().isoformat(),
            "version": __version__,
            "train_args": vars(self.args),
            "license": "AGPL-3.0 (https://ultralytics.com/license)",
            "docs": "https://docs.ultralytics.com",
        }
        ckpt_f = {
            "epoch": self.epoch,
            "best_fitness": self.best_fitness,
            "stopper": {"best_fitness": self.stopper.best_fitness, "best_epoch": self.stopper.best_epoch},
            "model": None,
            "ema": f,
            "ema_g": g,
            "best_fitness_g": self.best_fitness_g,
            "updates": self.ema.updates,
            "optimizer": convert_optimizer_state_dict_to_fp16(deepcopy(self.optimizer.state_dict())),
            "scaler": self.scaler.state_dict(),
            "train_metrics": {**self.metrics, "fitness": self.fitness},
            "train_results": self.read_results_csv(),
            "coteach": {**self.coteach.to_dict(), "role": "f"},
            **common,
        }
        self.wdir.mkdir(parents=True, exist_ok=True)
        for stale in self.wdir.glob(".*.pt.tmp*"):  # left by a process killed mid-write (atomic_write_bytes)
            if stale.name.rsplit("tmp", 1)[-1] != str(os.getpid()):
                stale.unlink(missing_ok=True)
        live = unwrap_model(self.model)
        judges = live.judges  # judges and selection memory: only last.pt (the resume file) carries them
        memory = live.criterion.memory if live.criterion is not None else None
        extents = live.criterion.extent_memory if live.criterion is not None else None
        pool = self._pool if self.coteach.mine_pool is not None else None  # the streaks so far
        hist = live.criterion.class_hist if live.criterion is not None else None  # class_rates: this epoch's readings
        resume_only = {**({} if judges is None else {"judges": tuple(self._snapshot(j) for j in judges)}),
                       **({} if memory is None else {"select_memory": {k: m.state_dict() for k, m in memory.items()}}),
                       **({} if extents is None else {"extent_memory": {k: m.state_dict()
                                                                        for k, m in extents.items()}}),
                       **({} if not pool else {"mined_pool": dict(pool)}),
                       **({} if self._refined is None else {"refined_labels": dict(self._refined)}),
                       **({} if hist is None else {"class_readings": hist.cpu().clone()})}
        last = _serialize({**ckpt_f, **resume_only})
        atomic_write_bytes(self.last, last)
        data = None if resume_only else last  # the resume-only-free bytes, serialised only if a file below needs them
        if self.best_fitness == self.fitness:
            data = data or _serialize(ckpt_f)
            atomic_write_bytes(self.best, data)
        if (self.save_period > 0) and (self.epoch % self.save_period == 0):
            atomic_write_bytes(self.wdir / f"epoch{self.epoch}.pt", data or _serialize(ckpt_f))
        if g is not None:
            ckpt_g = {
                "epoch": -1,  # a finished model, like a stripped checkpoint: resume goes through last.pt
                "best_fitness": self.best_fitness_g,
                "model": None,
                "ema": g,
                "train_metrics": {"fitness": self.fitness_g},
                "coteach": {**self.coteach.to_dict(), "role": "g"},
                **common,
            }
            data_g = _serialize(ckpt_g)
            atomic_write_bytes(self.last_g, data_g)
            if self.best_fitness_g is not None and self.best_fitness_g == self.fitness_g:
                atomic_write_bytes(self.best_g, data_g)
        return True

    def _pair_from_ckpt(self, ckpt) -> CoTeachPair:
        g = ckpt.get("ema_g") if self.has_peer else None
        if self.has_peer and g is None:
            raise RuntimeError(
                f"{self.args.resume if isinstance(self.args.resume, str) else 'checkpoint'}: has no 'ema_g' (model g), "
                "so it was not written by a co-teaching run"
            )
        return CoTeachPair(ckpt["ema"], g, self.coteach)

    def _load_checkpoint_state(self, ckpt):
        """Upstream restore of optimizer, scaler, EMA and stopper, with the EMA of both models."""
        if ckpt.get("ema") is not None:
            ckpt = {**ckpt, "ema": self._pair_from_ckpt(ckpt)}
        super()._load_checkpoint_state(ckpt)
        self.best_fitness_g = ckpt.get("best_fitness_g")
        if self.has_peer and ckpt.get("judges") is not None:  # agree-frozen: the judges taken before the interruption
            unwrap_model(self.model).freeze_judges(*ckpt["judges"])
        if self.has_peer and ckpt.get("select_memory") is not None and self.uses_memory:  # the readings so far
            unwrap_model(self.model).memory_state = ckpt["select_memory"]  # loaded with the criterion
        if self.has_peer and ckpt.get("extent_memory") is not None and self.coteach.extent_memory is not None:
            unwrap_model(self.model).extent_memory_state = ckpt["extent_memory"]  # likewise
        if self.has_peer and ckpt.get("class_readings") is not None and self.coteach.class_rates != "none":
            unwrap_model(self.model).class_readings_state = ckpt["class_readings"]  # loaded with the criterion
        if self.has_peer and ckpt.get("mined_pool") is not None and self.coteach.mine_pool is not None:
            self._pool = dict(ckpt["mined_pool"])  # each image's candidates and streaks: the next pass goes on from them
        if self.has_peer and ckpt.get("refined_labels") is not None and self.coteach.refine_every is not None:
            self._refined = dict(ckpt["refined_labels"])  # given to the train set once the set-up is done

    def resume_training(self, ckpt):
        """Resume epoch and state of both models (upstream 8.4.190 minus its end-to-end head branch)."""
        if ckpt is None or not self.resume:
            return
        start_epoch = ckpt.get("epoch", -1) + 1
        assert 0 < start_epoch < self.epochs, (
            f"{self.args.model} training to {self.epochs} epochs is finished, nothing to resume."
        )
        LOGGER.info(f"Resuming co-teaching {self.args.model} from epoch {start_epoch + 1} to {self.epochs} epochs")
        self._load_checkpoint_state(ckpt)
        self.start_epoch = start_epoch
        if RANK in {-1, 0}:
            self._trim_results(start_epoch)

    def _trim_results(self, epochs_done: int) -> None:
        """Drop ``results.csv`` rows past the checkpoint (a run killed after logging epoch e but before saving it
        would otherwise log e twice)."""
        if not self.csv.is_file():
            return
        lines = self.csv.read_text().splitlines(keepends=True)
        keep = lines[:1] + [ln for ln in lines[1:] if ln.strip() and float(ln.split(",")[0]) <= epochs_done]
        if len(keep) != len(lines):
            atomic_write_bytes(self.csv, "".join(keep).encode())

    def _handle_nan_recovery(self, epoch):
        """Detect a NaN/Inf loss or fitness and restore both models from ``last.pt``.

        Mirrors ``BaseTrainer._handle_nan_recovery`` of ultralytics 8.4.190, loading the pair instead of one model.
        """
        loss_nan = self.loss is not None and not self.loss.isfinite()
        fitness_nan = self.fitness is not None and not np.isfinite(self.fitness)
        corrupted = RANK in {-1, 0} and (loss_nan or fitness_nan)
        reason = "Loss NaN/Inf" if loss_nan else "Fitness NaN/Inf"
        corrupted = from_rank0(corrupted)  # every rank recovers, or none (the identity in one process)
        if not corrupted:
            return False
        if epoch == self.start_epoch:
            LOGGER.warning(f"{reason} detected but can not recover from last.pt...")
            return False
        if not self.last.exists():
            raise RuntimeError(f"{reason} detected but no valid last.pt is available for recovery")
        self.nan_recovery_attempts += 1
        if self.nan_recovery_attempts > 3:
            raise RuntimeError(f"Training failed: NaN persisted for {self.nan_recovery_attempts} epochs")
        LOGGER.warning(f"{reason} detected (attempt {self.nan_recovery_attempts}/3), recovering from last.pt...")
        self._model_train()
        ckpt = torch.load(self.last, map_location="cpu", weights_only=False)
        state = self._pair_from_ckpt(ckpt).float().state_dict()
        if not all(torch.isfinite(v).all() for v in state.values() if isinstance(v, torch.Tensor)):
            raise RuntimeError(f"Checkpoint {self.last} is corrupted with NaN/Inf weights")
        unwrap_model(self.model).load_state_dict(state)
        self._load_checkpoint_state(ckpt)
        self.scheduler.last_epoch = epoch - 1
        return True


ANCHOR_GAINS = {"box": 0.05, "cls": 0.3}  # the paper's (= YOLOv5 hyp.scratch-high) gains of the anchor head
# the anchor-free head's gains for noisy labels (``box_gains: noisy``, opt-in; Ultralytics: box 7.5, dfl 1.5). Measured
# on the demo (benchmarks/README.md, "Loss gains for noisy boxes", "Training length"): at 25 epochs plain training on
# the default mix +0.021 mAP50-95, harsh +0.079; at 50 epochs neutral, at 100 epochs −0.010 for the pair (mean of the
# last 5 epochs)
NOISY_LABEL_GAINS = {"box": 3.0, "dfl": 3.0}


def is_anchor_model(model) -> bool:
    """True for an anchor-based model config, or one of our checkpoints holding an anchor-based model."""
    from .anchor import is_anchor_cfg

    if model is None:
        return False
    if isinstance(model, nn.Module):
        return hasattr(model.model[-1], "anchor_wh")
    if str(model).endswith(".pt") and Path(model).is_file():
        if is_upstream_checkpoint(model):
            return True
        ck = read_checkpoint(model)
        m = ck.get("ema") or ck.get("model")
        return m is not None and hasattr(m.model[-1], "anchor_wh")
    return is_anchor_cfg(model)


def _serialize(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _update_forget_rate(trainer: CoTeachTrainer) -> None:
    """``on_train_epoch_start``: set r_e for this epoch (the paper counts epochs from 1)."""
    pair = unwrap_model(trainer.model)
    cfg = trainer.coteach
    rate = scheduled = forget_rate(trainer.epoch + 1, cfg.noise_rate, cfg.ramp_epochs) if trainer.has_peer else 0.0
    memory = trainer_memory(trainer)
    if trainer.has_peer and cfg.rate_cap == "mixture":  # beyond the paper: follow the previous epoch's scores
        if memory is not None:  # or, with the memory, every box's running mean so far (both peers' readings)
            sep = mixture_separation(np.concatenate([m[c > 0] for m, c in memory[0].values()]))  # (0, 0): too few
            trainer.memory_separation = sep[0]
            cap = torch.tensor([separation_cap(*sep, *MEMORY_SEPARATION)])
        else:
            seen = pair.criterion.pop_scores() if pair.criterion is not None else torch.zeros(0)
            cap = torch.tensor([mixture_cap(seen.numpy()) if len(seen) else 0.0])
        if world_size() > 1:  # every rank the same rate (the selection is global over ranks)
            torch.distributed.all_reduce(cap.to(trainer.device))
            cap = cap / world_size()
        trainer.rate_cap = float(cap)
        rate = min(rate, trainer.rate_cap)
    pair.rate = rate
    if trainer.has_peer and cfg.needs_judges and pair.judges is None and cfg.noise_rate > 0 and (
            trainer.epoch + 1 >= cfg.judge_epoch if cfg.judge_epoch is not None
            else scheduled >= cfg.noise_rate):  # by default taken when the (uncapped) schedule reaches r̂
        src = trainer.ema.ema if trainer.ema is not None else pair  # the EMA models, as validated and shipped
        pair.freeze_judges(src.model_f, src.model_g)
        LOGGER.info(f"co-teaching: judges frozen at epoch {trainer.epoch + 1} "
                    f"({'select_judges=' + cfg.select_judges if cfg.select_judges != 'none' else 'agree-frozen'})")
    if memory is not None and trainer.epoch > trainer.start_epoch and RANK in {-1, 0}:
        n = int(getattr(trainer.train_loader.dataset, "n_box_ids", 0)) or 1
        count = memory[0]["f"][1]
        LOGGER.info(f"co-teaching: selection memory has read {int((count > 0).sum()) / n:.0%} of the {n} train boxes, "
                    f"{float(count.sum()) / n:.1f} times each on average"
                    + (f"; its means' modes are D = {trainer.memory_separation:.2f} apart, the forget rate capped at "
                       f"{trainer.rate_cap:.3f}" if cfg.rate_cap == "mixture" and trainer.has_peer else ""))
    if cfg.mine_pool is not None and trainer.has_peer and rate > 0 and trainer.epoch > 0:  # resumed: as unbroken
        refresh_mined_pool(trainer)
    if trainer.has_peer and cfg.class_rates != "none":  # each class's share of its drops, from last epoch's readings
        if pair.criterion is None:  # a resumed run's first epoch starts before its first loss builds it
            pair.criterion = pair.init_criterion()
        scales = pair.criterion.update_class_scales()
        trainer.class_scales = scales.tolist()
        if rate > 0 and RANK in {-1, 0}:
            names = trainer.data.get("names", {})  # a dict once Ultralytics has checked the dataset
            shares = ", ".join(f"{names.get(i, i)} {v:.2f}" for i, v in enumerate(trainer.class_scales))
            LOGGER.info(f"co-teaching: class_rates: each class keeps this share of its drops: {shares}")
    start = cfg.refine_start or cfg.ramp_epochs
    if trainer.has_peer and refine_due(trainer.epoch, start, cfg.refine_every):
        refine_in_run(trainer)  # every rank: rank 0 reviews, all train on its refinement
    elif (trainer.has_peer and cfg.refine_gate == "persist" and cfg.refine_every is not None
          and trainer.epoch == start - cfg.refine_every > 0 and RANK in {-1, 0}):
        review_in_run(trainer)  # the review the first refinement's gate compares with; nothing is refined yet
    if pair.criterion is not None:
        crit = pair.criterion  # counted per epoch
        crit.mined = crit.relabelled = crit.reboxed = crit.extents_kept = crit.class_corrected = 0
        pair.criterion.moved_sum, pair.criterion.moved_n = 0.0, 0  # so is the share of moved boxes


@torch.no_grad()
@global_rng_kept()  # a pass the plain trainer does not make: the augmentation stream stays as it was
def refresh_mined_pool(trainer: CoTeachTrainer) -> int:
    """``mine_pool``: both EMA models detect on every train image without augmentation; the objects both find at
    ``mine_conf`` that no label covers (``mining.agreed_unlabelled``, outside the ignore regions) extend each image's
    pool (``mining.update_pool``), and those found ``mine_pool`` passes in a row become boxes of that image for the
    coming epoch (``IgnoreRegionDataset.mined_pool``, in memory only: no label file is touched). Returns how many."""
    from .mining import agreed_unlabelled, pooled_boxes, top_detections, update_pool

    cfg, live = trainer.coteach, unwrap_model(trainer.model)
    if live.criterion is None:  # a resumed run's first epoch starts before its first loss builds it
        live.criterion = live.init_criterion()
    crit = live.criterion
    train_ds = trainer.train_loader.dataset
    if not isinstance(train_ds, IgnoreRegionDataset):
        raise ValueError(f"coteach key 'mine_pool' needs a detection dataset, got {type(train_ds).__name__}")
    if trainer._pool_loader is None:  # the train split as validation sees it: no augmentation
        trainer._pool_loader = train_split_loader(trainer)
    if trainer._pool is None:  # a resumed run has last.pt's
        trainer._pool = {}
    src = trainer.ema.ema if trainer.ema is not None else live
    models = (src.model_f, src.model_g)
    modes = [m.training for m in models]
    for m in models:
        m.eval()
    fam, conf, pool = crit.loss_f, float(cfg.mine_conf), trainer._pool
    try:
        for batch in trainer._pool_loader:
            batch = trainer.preprocess_batch(batch)
            img = batch["img"]
            hw = img.shape[2:]
            det = [fam.detections(fam.decode(m(img))) for m in models]  # (B, A, 4 + nc) normalised input xyxy
            bidx = batch["batch_idx"].view(-1).long().to(img.device)
            labels = xywh2xyxy(batch["bboxes"].float().to(img.device))
            scale = torch.tensor([hw[1], hw[0], hw[1], hw[0]], dtype=torch.float32, device=img.device)
            for b, im_file in enumerate(batch["im_file"]):
                d_f, d_g = (top_detections(d[b, :, :4], d[b, :, 4:], conf) for d in det)
                found = agreed_unlabelled(d_f, d_g, labels[bidx == b])
                if len(found):  # to the original image's normalised xyxy, where the train labels live
                    found[:, 1:] = letterbox_to_original(found[:, 1:] * scale, hw, batch["ori_shape"][b],
                                                         batch["ratio_pad"][b])
                    regions = train_ds.regions.get(im_file)
                    if regions is not None and len(regions):
                        r = xywh2xyxy(torch.as_tensor(regions, dtype=torch.float32, device=found.device))
                        centre = (found[:, 1:3] + found[:, 3:5]) / 2
                        found = found[~points_in_regions(centre, r, torch.zeros(len(r), dtype=torch.long), 1)[0]]
                new = update_pool(pool.get(im_file, found.new_zeros((0, 6))), found.cpu())
                if len(new):
                    pool[im_file] = new
                else:
                    pool.pop(im_file, None)
    finally:
        for m, t in zip(models, modes):
            m.train(t)
    active = {}
    for im_file, p in pool.items():
        q = pooled_boxes(p, int(cfg.mine_pool))
        if len(q):
            active[im_file] = torch.cat([q[:, :1], xyxy2xywh(q[:, 1:].clamp(0, 1))], 1).numpy().astype(np.float32)
    train_ds.mined_pool = active
    trainer.train_loader.reset()  # the workers hold a copy of the dataset: start them again on the new labels
    n = int(sum(len(v) for v in active.values()))
    trainer.pooled = n
    LOGGER.info(f"co-teaching: mined pool holds {n} boxes found {cfg.mine_pool}+ epochs in a row "
                f"({sum(len(v) for v in pool.values())} candidates in {len(pool)} images)")
    return n


def give_refined(trainer: CoTeachTrainer, refined: dict) -> None:
    """Make ``refined`` (im_file → ((n, 5) class + cx cy w h, (n,) source rows), tensors as ``last.pt`` keeps them)
    the labels the train set serves from its next sample on."""
    trainer._refined = refined
    trainer.train_loader.dataset.refined = {k: (r.numpy(), s.numpy()) for k, (r, s) in refined.items()}
    trainer.train_loader.reset()  # the workers hold a copy of the dataset: start them again on the new labels


@torch.no_grad()
def refine_in_run(trainer: CoTeachTrainer) -> dict | None:
    """``refine_every``: both EMA models review the train split's given labels (``review.build_review``, written to
    ``refine/review_e<E>.csv``, E the epochs done) and its refinement (``refine.refine_with_sources``, the
    ``RefineConfig`` defaults) becomes the labels of every coming epoch until the next refinement (in memory:
    ``IgnoreRegionDataset.refined``; no label file changes). Under DDP every rank calls it: rank 0 reviews and
    refines, and every rank trains on what rank 0 decided (``distributed.from_rank0``). Returns the refinement's
    counts (None on the other ranks)."""
    train_ds = trainer.train_loader.dataset
    if not isinstance(train_ds, IgnoreRegionDataset):
        raise ValueError(f"coteach key 'refine_every' needs a detection dataset, got {type(train_ds).__name__}")
    refined, counts = review_and_refine(trainer) if RANK in {-1, 0} else (None, None)
    give_refined(trainer, from_rank0(refined))
    return counts


def review_in_run(trainer: CoTeachTrainer) -> Path:
    """Both EMA models review the train split's given labels now (``refine/review_e<E>.csv``, E the epochs done):
    the review of an in-run refinement (:func:`review_and_refine`), or under ``refine_gate: persist`` the one before
    the first refinement, which its gate compares with. Returns the review's path."""
    pair = unwrap_model(trainer.model)
    if pair.criterion is None:  # a resumed run's first epoch starts before its first loss builds it
        pair.criterion = pair.init_criterion()
    out = trainer.save_dir / "refine" / f"review_e{trainer.epoch}.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    ema = trainer.ema.ema if trainer.ema is not None else pair
    models = (ema.model_f, ema.model_g)
    modes = [m.training for m in models]
    for m in models:
        m.eval()
    try:
        build_review(trainer, out=out, conf=float(trainer.coteach.review_conf))
    finally:
        for m, t in zip(models, modes):
            m.train(t)
    return out


def latest_review(folder: Path, before: int | None = None) -> Path | None:
    """The latest in-run review in ``folder`` (``review_e<E>.csv``), of those with E < ``before`` when given."""
    found = [(int(p.stem[len("review_e"):]), p) for p in Path(folder).glob("review_e*.csv")
             if p.stem[len("review_e"):].isdigit()]
    found = [(e, p) for e, p in found if before is None or e < before]
    return max(found)[1] if found else None


def review_and_refine(trainer: CoTeachTrainer) -> tuple[dict, dict]:
    """The review and refinement of :func:`refine_in_run` (rank 0): the refined labels (im_file → (rows, sources),
    as :func:`give_refined` takes them) and the counts."""
    import pandas as pd

    train_ds = trainer.train_loader.dataset
    out = review_in_run(trainer)
    review, cfg = pd.read_csv(out), trainer.coteach.refine_config()
    offsets, floors = review_size_offsets(review, cfg), review_gate_floors(review, cfg)
    moved_before = None
    if cfg.rebox and cfg.rebox_gate == "persist":  # what the review before would have moved (none: nothing moves)
        before = latest_review(out.parent, before=trainer.epoch)
        moved_before = rebox_candidates(pd.read_csv(before), cfg) if before is not None else set()
    labels, sources, counts = refine_with_sources(review, cfg, offsets, floors, moved_before)
    root = Path(trainer.data.get("path") or ".")
    refined = {}
    for lb in train_ds.labels:
        key = image_key(lb["im_file"], root)
        if key in labels:
            rows = torch.tensor(labels[key], dtype=torch.float32).view(-1, 5)
            refined[lb["im_file"]] = (rows, torch.tensor(sources[key], dtype=torch.long))
    LOGGER.info(f"co-teaching: labels refined after epoch {trainer.epoch} from {out.name} "
                f"({', '.join(f'{k} {v}' for k, v in counts.items())}; {_offsets_line(offsets, trainer.data)}"
                f"{_gate_line(cfg, floors, trainer.data)}); "
                f"training on them from now on")
    return refined, counts


def _gate_line(cfg: RefineConfig, floors: dict | None, data: dict) -> str:
    """The ``refine_gate`` part of the log line (empty without a gate): ``; boxes may move (gate class): car, sign``,
    or under ``spread`` each class's floor, ``; boxes may move (gate spread) under IoU car 0.71, sign 0.7``; with
    ``rebox_recall`` the gate names it, ``(gate none, recall >= 0.5)`` (a class below it has floor 0)."""
    if not cfg.rebox or (cfg.rebox_gate == "none" and cfg.rebox_recall is None):
        return ""
    names = {int(k): v for k, v in (data.get("names") or {}).items()}
    if floors is None and cfg.rebox_gate == "persist":
        return "; boxes may move (gate persist): those the review before would have moved too"
    if floors is None:
        return f"; boxes may move (gate {cfg.rebox_gate}): where the pair agrees with itself better than with the label"
    gate = f"gate {cfg.rebox_gate}" + ("" if cfg.rebox_recall is None else f", recall >= {cfg.rebox_recall}")
    if cfg.rebox_gate == "spread":
        return (f"; boxes may move ({gate}) under IoU "
                f"{', '.join(f'{names.get(c, c)} {round(v, 3)}' for c, v in floors.items()) or 'no class'}")
    # class, or none / box with the recall gate (their only floors): the classes that may move
    moving = ", ".join(str(names.get(c, c)) for c, v in floors.items() if v > 0)
    return f"; boxes may move ({gate}): {moving or 'no class'}"


def _offsets_line(offsets: dict, data: dict) -> str:
    """The in-run refinement's size offsets for its log line: ``size offsets w x h: car 1.05x1.06, ...``."""
    named = offsets_by_name(offsets, {int(k): v for k, v in (data.get("names") or {}).items()})
    return "size offsets w x h: " + (", ".join(f"{n} {o['w']}x{o['h']}" for n, o in named.items()) or "none")


__all__ = ["CoTeachTrainer", "CoTeachValidator", "atomic_write_bytes", "latest_review", "refine_in_run",
           "refresh_mined_pool"]
