"""Original YOLOv5 release checkpoints (``yolov5s.pt`` … as published by ultralytics/yolov5) as starting weights.

Those files pickle upstream's own classes (``models.yolo.DetectionModel``, ``models.common.C3``…), which are not
installable next to this package. ``load_upstream_checkpoint`` unpickles them with every upstream class mapped to a
plain ``nn.Module`` placeholder (parameters and buffers keep upstream's names), rebuilds the same network as an
``AnchorDetectionModel`` from the checkpoint's own yaml, and loads the weights: the module tree and parameter names
are upstream's (``model.24.m.0.weight``…); only the head's ``anchors`` buffer is called ``anchor_wh`` here.
"""

from __future__ import annotations

import pickle
import zipfile
from copy import deepcopy
from pathlib import Path

import torch
from torch import nn

UPSTREAM_PACKAGES = ("models", "utils")  # top-level packages of the ultralytics/yolov5 repository


class UpstreamModule(nn.Module):
    """Placeholder for any class of the ultralytics/yolov5 repository found in a pickle (state only, no forward)."""


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module.split(".")[0] in UPSTREAM_PACKAGES:
            return UpstreamModule
        return super().find_class(module, name)


class _PickleModule:  # what torch.load needs of a pickle module
    Unpickler = _Unpickler
    load = staticmethod(lambda f, **kw: _Unpickler(f, **kw).load())


def is_upstream_checkpoint(path: str | Path) -> bool:
    """True for a torch file that pickles classes of the ultralytics/yolov5 repository (``models.yolo``)."""
    p = Path(path)
    if not (p.is_file() and zipfile.is_zipfile(p)):
        return False
    with zipfile.ZipFile(p) as z:
        pkl = next((n for n in z.namelist() if n.endswith("data.pkl")), None)
        return pkl is not None and b"models.yolo" in z.read(pkl)


def upstream_yaml_to_ours(d: dict) -> dict:
    """Upstream's model dict → ours: the head layer becomes ``Detect [nc]`` (built as ``AnchorDetect`` from the
    top-level ``anchors``); ``depth_multiple`` / ``width_multiple`` are read by Ultralytics' parser as they are."""
    d = deepcopy(d)
    if not isinstance(d.get("anchors"), (list, tuple)):
        raise ValueError(f"upstream model yaml needs explicit anchors, got {d.get('anchors')!r}")
    last = d["head"][-1]
    if last[2] != "Detect":
        raise ValueError(f"only upstream detection models are supported, the last layer is {last[2]!r}")
    d["head"][-1] = [last[0], last[1], "Detect", ["nc"]]
    return d


def load_upstream_checkpoint(path: str | Path):
    """Build an ``AnchorDetectionModel`` with the weights of an original YOLOv5 checkpoint (its ``ema`` or ``model``).

    Raises:
        ValueError: Naming the file when its weights do not fit the network its yaml describes.
    """
    from .head import AnchorDetectionModel

    p = Path(path)
    ck = torch.load(p, map_location="cpu", pickle_module=_PickleModule, weights_only=False)
    src = (ck.get("ema") or ck.get("model")) if isinstance(ck, dict) else ck
    if src is None or not isinstance(getattr(src, "yaml", None), dict):
        raise ValueError(f"{p}: not a YOLOv5 checkpoint (no model with a yaml inside)")
    cfg = upstream_yaml_to_ours(src.yaml)
    model = AnchorDetectionModel(cfg, nc=int(cfg["nc"]), verbose=False)
    head = f"model.{len(model.model) - 1}."
    sd = {(head + "anchor_wh" if k == head + "anchors" else k): (v.float() if v.is_floating_point() else v)
          for k, v in src.state_dict().items()}
    ours = model.state_dict()
    missing = [k for k in ours if k not in sd]
    bad = [k for k in ours if k in sd and sd[k].shape != ours[k].shape]
    if missing or bad:
        raise ValueError(f"{p}: weights do not fit the network of its yaml (missing {missing[:5]}, shape {bad[:5]})")
    model.load_state_dict({k: sd[k] for k in ours})  # upstream-only extras (e.g. an old anchor_grid buffer) dropped
    names = getattr(src, "names", None)
    if names is not None:
        model.names = dict(enumerate(names)) if isinstance(names, (list, tuple)) else dict(names)
    return model
