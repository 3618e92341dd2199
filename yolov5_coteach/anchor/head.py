"""The original anchor-based YOLOv5 detection head with objectness, inside Ultralytics' model system.

Ported from ultralytics/yolov5 (AGPL-3.0) at commit 5081342f04fb287fc2e5f2b5a4e06752b7937b1c:
``models/yolo.py`` (``Detect``, ``DetectionModel._initialize_biases``) and ``utils/autoanchor.py``
(``check_anchor_order``). Differences from upstream, all for Ultralytics' downstream code:

- ``AnchorDetect`` subclasses Ultralytics' ``Detect`` (so its exporter, ``fuse``, ``_apply`` and task guessing treat it
  as a detection head) but builds only upstream's layers: ``m`` (one 1×1 conv per level) and the anchors, stored in
  grid units (upstream divides them by the stride after the build) as the buffer ``anchor_wh`` (Ultralytics'
  ``Detect`` uses the name ``anchors`` for something else).
- Inference returns Ultralytics' layout, ``(B, 4 + nc, N)`` with xywh in pixels and class scores multiplied by
  objectness (upstream returns ``(B, N, 5 + nc)``), so Ultralytics' NMS, validator, predictor and exporter need no
  change. Training returns upstream's raw per-level tensors ``(B, na, ny, nx, 5 + nc)``.
"""

from __future__ import annotations

import math
import re
from copy import deepcopy
from pathlib import Path

import torch
from torch import nn

from ..compat import LOGGER, Detect, DetectionModel, yaml_model_load

CFG_DIR = Path(__file__).resolve().parent
SCALES = "nslmx"


class AnchorDetect(Detect):
    """YOLOv5's anchor-based head: per level, ``na`` anchors × (4 box + 1 objectness + nc class) outputs.

    Args:
        nc (int): Number of classes.
        anchors (list[list[float]]): Per level ``[w0, h0, w1, h1, ...]`` in pixels.
        ch (tuple[int, ...]): Input channels of each level.
    """

    def __init__(self, nc: int = 80, anchors=(), ch=()):
        """Build upstream's output convolutions; the anchors become grid units once the strides are known."""
        nn.Module.__init__(self)  # not Detect.__init__: none of the anchor-free layers
        self.nc = nc
        self.no = nc + 5  # outputs per anchor
        self.nl = len(anchors)
        self.na = len(anchors[0]) // 2
        self.reg_max = 1  # no DFL (read by Ultralytics' exporter)
        self.register_buffer("anchor_wh", torch.tensor(anchors, dtype=torch.float32).view(self.nl, -1, 2))
        self.m = nn.ModuleList(nn.Conv2d(x, self.no * self.na, 1) for x in ch)
        self.cv2, self.cv3 = nn.ModuleList(), None  # Ultralytics' BaseModel.load / is_fused look for these
        self.stride = torch.zeros(self.nl)
        self.inplace = True
        self.grid = [torch.empty(0) for _ in range(self.nl)]
        self.anchor_grid = [torch.empty(0) for _ in range(self.nl)]

    def forward(self, x: list[torch.Tensor]):
        """Raw ``(B, na, ny, nx, no)`` per level in training; ``(B, 4 + nc, N)`` (and the raw list) in inference."""
        z = []
        for i in range(self.nl):
            x[i] = self.m[i](x[i])
            bs, _, ny, nx = x[i].shape
            x[i] = x[i].view(bs, self.na, self.no, ny, nx).permute(0, 1, 3, 4, 2).contiguous()
            if not self.training:
                if self.dynamic or self.grid[i].shape[2:4] != x[i].shape[2:4]:
                    self.grid[i], self.anchor_grid[i] = self._make_grid(nx, ny, i)
                xy, wh, conf = x[i].sigmoid().split((2, 2, self.nc + 1), 4)
                xy = (xy * 2 + self.grid[i]) * self.stride[i]
                wh = (wh * 2) ** 2 * self.anchor_grid[i]
                scores = conf[..., 1:] * conf[..., :1]  # class probability × objectness (Ultralytics' one score)
                z.append(torch.cat((xy, wh, scores), 4).view(bs, self.na * nx * ny, 4 + self.nc))
        if self.training:
            return x
        y = torch.cat(z, 1).permute(0, 2, 1)  # (B, 4 + nc, N)
        return y if self.export else (y, x)

    def _make_grid(self, nx: int = 20, ny: int = 20, i: int = 0):
        d, t = self.anchor_wh.device, self.anchor_wh.dtype
        shape = 1, self.na, ny, nx, 2
        yv, xv = torch.meshgrid(torch.arange(ny, device=d, dtype=t), torch.arange(nx, device=d, dtype=t), indexing="ij")
        grid = torch.stack((xv, yv), 2).expand(shape) - 0.5  # y = 2.0 * x - 0.5
        anchor_grid = (self.anchor_wh[i] * self.stride[i]).view((1, self.na, 1, 1, 2)).expand(shape)
        return grid, anchor_grid

    def check_anchor_order(self) -> None:
        """Flip the anchors if their size order disagrees with the stride order (upstream ``check_anchor_order``)."""
        a = self.anchor_wh.prod(-1).mean(-1).view(-1)
        da, ds = a[-1] - a[0], self.stride[-1] - self.stride[0]
        if da and (da.sign() != ds.sign()):
            LOGGER.info("AutoAnchor: reversing anchor order")
            self.anchor_wh[:] = self.anchor_wh.flip(0)

    def initialize_biases(self, cf: torch.Tensor | None = None) -> None:
        """Upstream's bias prior: 8 objects per 640² image, class prior 0.6 / nc (or the class frequencies ``cf``)."""
        for mi, s in zip(self.m, self.stride):
            b = mi.bias.view(self.na, -1)
            b.data[:, 4] += math.log(8 / (640 / s) ** 2)
            b.data[:, 5 : 5 + self.nc] += (
                math.log(0.6 / (self.nc - 0.99999)) if cf is None else torch.log(cf / cf.sum())
            )
            mi.bias = nn.Parameter(b.view(-1), requires_grad=True)

    def bias_init(self):
        """Ultralytics calls this once after its build; ``AnchorDetectionModel`` initialises the biases itself."""


def is_anchor_cfg(cfg) -> bool:
    """True for one of our anchor-based model configs: a dict with ``anchors``, or a name like ``yolov5m-anchor.yaml``."""
    if isinstance(cfg, dict):
        return "anchors" in cfg
    return bool(re.search(r"-anchor\.ya?ml$", str(cfg)))


def load_anchor_cfg(cfg: str | Path) -> dict:
    """The model dict of ``yolov5{n,s,m,l,x}-anchor.yaml`` (ours, by name) or of a user's yaml with ``anchors``."""
    p = Path(cfg)
    if not p.is_file():
        m = re.fullmatch(r"yolov5([nslmx])-anchor\.ya?ml", p.name)
        if m is None:
            raise FileNotFoundError(
                f"model config {cfg!r} not found; built-in anchor-based configs: "
                + ", ".join(f"yolov5{s}-anchor.yaml" for s in SCALES)
            )
        d = yaml_model_load(CFG_DIR / "yolov5-anchor.yaml")
        d["scale"], d["yaml_file"] = m.group(1), p.name
        return d
    d = yaml_model_load(p)
    if "anchors" not in d:
        raise ValueError(f"{p}: an anchor-based model config needs an 'anchors' key")
    return d


class AnchorDetectionModel(DetectionModel):
    """Ultralytics ``DetectionModel`` whose head is the original anchor-based YOLOv5 head (``AnchorDetect``).

    Ultralytics' parser builds the backbone and neck (and its own ``Detect``, to find the strides); that head is then
    replaced by ``AnchorDetect`` on the same inputs, the anchors are put in grid units and ordered like the strides,
    and the biases get upstream's prior. Validation, NMS, ``predict`` and ``export`` are Ultralytics'.

    Args:
        cfg (str | dict): ``yolov5n-anchor.yaml`` … ``yolov5x-anchor.yaml``, a path, or a model dict with ``anchors``.
        ch (int): Input channels.
        nc (int, optional): Number of classes (overrides the config's).
        verbose (bool): Print the model summary.

    Examples:
        >>> model = AnchorDetectionModel("yolov5n-anchor.yaml", nc=3)
        >>> model.model[-1].anchor_wh.shape
        torch.Size([3, 3, 2])
    """

    def __init__(self, cfg="yolov5m-anchor.yaml", ch: int = 3, nc: int | None = None, verbose: bool = True):
        """Build as described in the class docstring."""
        d = deepcopy(cfg) if isinstance(cfg, dict) else load_anchor_cfg(cfg)
        super().__init__(d, ch=ch, nc=nc, verbose=False)
        old = self.model[-1]
        chs = [seq[0].conv.in_channels for seq in old.cv2]
        head = AnchorDetect(self.yaml["nc"], self.yaml["anchors"], chs)
        head.i, head.f, head.type = old.i, old.f, "yolov5_coteach.anchor.head.AnchorDetect"
        head.np = sum(p.numel() for p in head.parameters())
        head.stride = old.stride.clone()
        head.anchor_wh /= head.stride.view(-1, 1, 1)  # pixels -> grid units, as upstream after its build
        head.check_anchor_order()
        head.initialize_biases()
        self.model[-1] = head
        self.stride = head.stride
        if verbose:
            self.info()
            LOGGER.info("")

    @property
    def coteach_loss_family(self):
        """The co-teaching loss family of this head (``loss.build_loss_family`` reads it)."""
        from .loss import AnchorLoss

        return AnchorLoss

    def init_criterion(self):
        """The ported YOLOv5 loss (``ComputeLoss``): validation losses and plain use outside co-teaching."""
        from .loss import ComputeLoss

        return ComputeLoss(self)
