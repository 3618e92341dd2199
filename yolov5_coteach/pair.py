"""Two detectors as one ``nn.Module`` (STYLE.md §6), so one optimizer, EMA, GradScaler and DDP wrap serve both."""

from __future__ import annotations

from copy import deepcopy

import torch
from torch import nn

from .config import CoTeachConfig
from .criterion import CoTeachCriterion
from .loss import build_loss_family


class CoTeachPair(nn.Module):
    """Model pair f, g trained in lockstep on the same mini-batch.

    ``forward(batch_dict)`` returns the co-teaching loss of both models; ``forward(tensor)`` runs f only (the pair
    is never exported: each model is saved alone and loads with ``YOLO()``). In mode ``none`` ``model_g`` is None
    and the pair is plain training of one model.

    Args:
        model_f (DetectionModel): First model.
        model_g (DetectionModel | None): Second model, same architecture, different initialisation.
        coteach (CoTeachConfig | dict, optional): Co-teaching settings (kept on the module so DDP workers,
            which receive only the pickled model, see them).

    Examples:
        >>> pair = CoTeachPair(DetectionModel("yolov5n.yaml"), DetectionModel("yolov5n.yaml"))
        >>> loss, items = pair(batch)
    """

    def __init__(self, model_f: nn.Module, model_g: nn.Module | None = None, coteach: CoTeachConfig | dict | None = None):
        """Wrap both models and copy the attributes Ultralytics reads from ``trainer.model``."""
        super().__init__()
        self.model_f = model_f
        self.model_g = model_g
        cfg = coteach if isinstance(coteach, CoTeachConfig) else CoTeachConfig.from_dict(coteach or {})
        self.coteach = cfg.to_dict()
        self.criterion = None
        self.rate = 0.0  # forget rate r_e, set by the trainer at each epoch start
        self.judges = None  # (f, g) frozen snapshots (agree-frozen gate, select_judges); a tuple, so not submodules
        self.memory_state = None  # select_memory: the readings of a resumed run, loaded when the criterion is built
        self.extent_memory_state = None  # extent_memory: likewise
        self.class_readings_state = None  # class_rates: the interrupted epoch's confidence readings, likewise
        self.size_edges = None  # size_strata: the train labels' size edges (the trainer sets them)
        for k in ("stride", "names", "nc", "yaml", "args"):
            if hasattr(model_f, k):
                setattr(self, k, getattr(model_f, k))

    @property
    def models(self) -> tuple[nn.Module, ...]:
        """The trained models, f first."""
        return (self.model_f,) if self.model_g is None else (self.model_f, self.model_g)

    def set_attrs(self, **kwargs) -> None:
        """Set attributes on the pair and on both models (``nc``, ``names``, ``args``, ``class_weights``...)."""
        for k, v in kwargs.items():
            setattr(self, k, v)
            for m in self.models:
                setattr(m, k, v)

    def set_head_attr(self, **kwargs) -> None:
        """Forward ``DetectionModel.set_head_attr`` to both models."""
        for m in self.models:
            m.set_head_attr(**kwargs)

    def init_criterion(self) -> CoTeachCriterion:
        """Build the co-teaching criterion from both models' loss families."""
        cfg = CoTeachConfig.from_dict(self.coteach)
        loss_g = build_loss_family(self.model_g) if self.model_g is not None else None
        criterion = CoTeachCriterion(build_loss_family(self.model_f), loss_g, cfg)
        criterion.size_edges = self.size_edges
        if self.memory_state is not None and criterion.memory is not None:
            for side, state in self.memory_state.items():
                criterion.memory[side].load_state_dict(state)
            self.memory_state = None
        if self.extent_memory_state is not None and criterion.extent_memory is not None:
            for side, state in self.extent_memory_state.items():
                criterion.extent_memory[side].load_state_dict(state)
            self.extent_memory_state = None
        if self.class_readings_state is not None and criterion.class_hist is not None:
            if tuple(self.class_readings_state.shape) == tuple(criterion.class_hist.shape):
                criterion.class_hist = self.class_readings_state.clone().float()
            self.class_readings_state = None
        return criterion

    def loss(self, batch: dict, preds=None):
        """Co-teaching loss of both models on ``batch``.

        Args:
            batch (dict): Ultralytics training batch (``img``, ``cls``, ``bboxes``, ``batch_idx``).
            preds (tuple, optional): ``(preds_f, preds_g)`` if already computed.

        Returns:
            (tuple[torch.Tensor, dict]): Loss vector and detached items, as ``DetectionModel.loss``.
        """
        if self.criterion is None:
            self.criterion = self.init_criterion()
        self.criterion.rate = float(self.rate)
        if preds is None:
            img = batch["img"]
            preds = (self.model_f(img), self.model_g(img) if self.model_g is not None else None)
        judge_preds = None
        if self.judges is not None and self.criterion.cfg.needs_judges and self.rate > 0:
            with torch.no_grad():  # frozen: their outputs are targets, never trained
                judge_preds = tuple(j(batch["img"]) for j in self.judges)
        return self.criterion(preds[0], preds[1], batch, judge_preds=judge_preds)

    def freeze_judges(self, model_f: nn.Module, model_g: nn.Module) -> None:
        """Take frozen copies of ``model_f`` and ``model_g`` (e.g. both EMA models) as the judges (``agree-frozen``
        box correction, ``select_judges``).

        They run in eval mode (their BatchNorm statistics stay as taken; both loss families read the raw maps from
        an inference output) under ``no_grad``, and are kept out of the pair's parameters and state dict (a tuple is
        not a submodule), so the optimizer, the EMA and ``.to()`` of the pair never touch them.
        """
        device = next(self.model_f.parameters()).device
        judges = []
        for m in (model_f, model_g):
            j = deepcopy(m).float().to(device).eval()
            for p in j.parameters():
                p.requires_grad_(False)
            judges.append(j)
        self.judges = tuple(judges)

    def forward(self, x, *args, **kwargs):
        """Loss for a batch dict; f's predictions for an image tensor."""
        if isinstance(x, dict):
            return self.loss(x, *args, **kwargs)
        return self.model_f(x, *args, **kwargs)


@torch.no_grad()
def models_identical(a: nn.Module, b: nn.Module) -> bool:
    """True when two models have the same floating-point state (co-teaching would then start degenerate)."""
    sa, sb = a.state_dict(), b.state_dict()
    if sa.keys() != sb.keys():
        return False
    return all(torch.equal(sa[k], sb[k]) for k in sa if sa[k].is_floating_point())
