"""The paper's detector: the original anchor-based YOLOv5 head with objectness and its loss (ported; see each module)."""

from .head import AnchorDetect, AnchorDetectionModel, is_anchor_cfg, load_anchor_cfg
from .loss import ComputeLoss, scaled_gains

__all__ = ["AnchorDetect", "AnchorDetectionModel", "ComputeLoss", "is_anchor_cfg", "load_anchor_cfg", "scaled_gains"]
