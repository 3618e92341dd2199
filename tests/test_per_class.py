"""benchmarks/per_class.py: per-class AP50 and AP50-95 read from a validator's AP table, by hand and on a run."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from per_class import class_aps, per_class  # noqa: E402


def test_class_aps_reads_the_first_column_and_the_row_mean_of_each_class():
    # row j is class ap_class_index[j]; AP50 is the IoU-0.50 column, AP50-95 the mean of the ten columns
    from ultralytics.utils.metrics import Metric

    box = Metric()  # what a validator fills: all_ap (rows: classes with a val object; columns: IoU 0.50 … 0.95)
    box.all_ap, box.ap_class_index = np.array([[0.9] + [0.4] * 9, [0.5] * 5 + [0.0] * 5]), np.array([1, 0])
    out = class_aps(box, {0: "car", 1: "person", 2: "sign"})
    assert list(out) == ["person", "car"]  # sign has no val object: no row, no entry
    assert out["person"] == pytest.approx((0.9, 0.45))
    assert out["car"] == pytest.approx((0.5, 0.25))


@pytest.mark.slow
def test_per_class_on_a_run_matches_its_validation(coteach_run):
    run = Path(coteach_run.save_dir)
    out = per_class(run)
    assert "all" in out and set(out) - {"all"} <= {"car", "person", "sign"}
    for ap50, ap in out.values():
        assert 0.0 <= ap <= ap50 <= 1.0
    classes = [v for k, v in out.items() if k != "all"]
    # the pair's "all" is the mean of f's and g's map50 / map, each the mean over the classes with a val object
    assert out["all"][0] == pytest.approx(sum(a for a, _ in classes) / len(classes), abs=1e-6)
    assert out["all"][1] == pytest.approx(sum(b for _, b in classes) / len(classes), abs=1e-6)
