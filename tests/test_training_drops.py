"""benchmarks/training_drops.py: the selection read on augmented train batches of a finished run."""

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from training_drops import training_drops  # noqa: E402

pytestmark = pytest.mark.slow


def test_training_drops_splits_one_batch_at_the_forget_rate(coteach_run):
    out = training_drops(Path(coteach_run.save_dir), rate=0.5, batches=1, batch_size=8)
    n = out["boxes"]
    assert n > 0 and out["dropped"]["n"] + out["kept"]["n"] == n
    assert out["dropped"]["n"] == n - math.ceil(0.5 * n)  # one mini-batch, ranked at once: k = ceil((1 − r)·N) kept
    for part in ("dropped", "kept"):
        assert sum(out[part]["classes"]) == out[part]["n"] and len(out[part]["classes"]) == 3
        for key in ("conf_f", "iou_f", "conf_g", "iou_g", "side_px"):
            q = out[part][key]
            assert len(q) == 3 and q == sorted(q)
            assert key == "side_px" or all(0.0 <= v <= 1.0 for v in q)
