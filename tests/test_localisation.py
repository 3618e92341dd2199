"""benchmarks/localisation.py: each object's best detection of its class, by hand."""

import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from localisation import match_objects, summarise  # noqa: E402


def test_each_object_gets_its_best_detection_of_its_class():
    gt = torch.tensor([[0, 0, 10, 10], [20, 20, 40, 30], [50, 50, 60, 60]], dtype=torch.float32)
    gt_cls = torch.tensor([0, 1, 0])
    det = torch.tensor([[0, 0, 12, 10],  # object 0, 20 % too wide: IoU 100/120
                        [20, 20, 40, 30],  # object 1's exact box with the wrong class: never its match
                        [21, 20, 41, 30],  # object 1 shifted by 1 px: IoU 190/210
                        [0, 0, 10, 30]], dtype=torch.float32)  # object 0 at IoU 1/3: below 0.5
    cls = torch.tensor([0, 0, 1, 0])
    conf = torch.tensor([0.9, 0.8, 0.5, 0.7])
    m = match_objects(det, cls, conf, gt, gt_cls)  # object 2: nothing near it
    assert np.allclose(m["iou"], [100 / 120, 190 / 210])
    assert np.allclose(np.exp(m["log_w"]), [1.2, 1.0]) and np.allclose(np.exp(m["log_h"]), [1.0, 1.0])
    assert np.allclose(m["dx"], [0.1, 0.05]) and np.allclose(m["dy"], [0.0, 0.0])
    assert np.allclose(m["conf"], [0.9, 0.5])
    s = summarise(m)
    assert s["matched"] == 2 and math.isclose(s["w_ratio"], math.sqrt(1.2), rel_tol=1e-6)
    assert math.isclose(s["centre"], 0.075, rel_tol=1e-6)
    assert math.isclose(s["corr_conf_iou"], -1.0, rel_tol=1e-6)  # two points: the surer one is the worse placed
    empty = summarise(match_objects(det[:0], cls[:0], conf[:0], gt, gt_cls))
    assert empty["matched"] == 0 and math.isnan(empty["iou"]) and math.isnan(empty["corr_conf_iou"])
