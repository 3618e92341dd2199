"""benchmarks/false_positives.py: every detection gets one kind, by hand on one image."""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from false_positives import classify  # noqa: E402


def test_each_detection_gets_one_kind_greedily_by_confidence():
    size = 100
    boxes = [(0, 0.2, 0.2, 0.2, 0.2), (1, 0.6, 0.6, 0.2, 0.2)]  # a car at [10, 30]², a person at [50, 70]²
    distractors = [(2, 0.5, 0.15, 0.2, 0.1)]  # [40, 60] x [10, 20]
    det = torch.tensor([[10, 10, 30, 30],  # the car: true positive
                        [11, 10, 31, 30],  # the car again (IoU 0.905): duplicate
                        [50, 50, 70, 70],  # the person called a car: wrong class
                        [40, 10, 60, 20],  # on the distractor
                        [80, 80, 95, 95],  # on nothing
                        [60, 50, 80, 70]], dtype=torch.float32)  # the person at IoU 1/3: poorly localised
    cls = torch.tensor([0, 0, 0, 1, 0, 1])
    conf = torch.tensor([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    out = classify(det, cls, conf, boxes, distractors, size)
    assert out == {"tp": 1, "wrong": 1, "distractor": 1, "duplicate": 1, "loc": 1, "background": 1,
                   "fn": 1, "objects": 2, "distractors": 1, "distractors_hit": 1}
    # the lower-confidence copy cannot take the match of the higher one: swap their confidences
    out = classify(det[:2], cls[:2], torch.tensor([0.8, 0.9]), boxes, distractors, size)
    assert (out["tp"], out["duplicate"], out["fn"]) == (1, 1, 1)
