import numpy as np
import pytest

from yolov5_coteach.instrument import auroc, find_noise_log, selection_quality


def test_auroc_hand_numbers():
    assert auroc(np.array([0.9, 0.2, 0.5, 0.1]), np.array([True, False, True, False])) == 1.0
    assert auroc(np.array([0.1, 0.9]), np.array([True, False])) == 0.0
    # positives 0.5, 0.3 vs negatives 0.5, 0.1: pairs (0.5>0.5 tie=.5, 0.5>0.1=1, 0.3>0.5=0, 0.3>0.1=1) -> 2.5/4
    assert auroc(np.array([0.5, 0.3, 0.5, 0.1]), np.array([True, True, False, False])) == pytest.approx(0.625)
    assert np.isnan(auroc(np.array([1.0]), np.array([True])))


def test_selection_quality_hand_numbers():
    loss = np.array([0.1, 0.9, 0.8, 0.2, np.nan, 0.7])
    tags = ["clean", "halluc", "clean", "loose+wrong", "wrong", "wrong"]
    q = selection_quality(loss, tags, 0.4)  # 5 rankable -> drop round(2) = 2 highest: 0.9 (halluc), 0.8 (clean)
    assert q["precision"] == 0.5  # 1 of 2 dropped is noisy
    assert q["recall"] == 0.25  # 1 of 4 noisy boxes dropped (the NaN one can never be dropped)
    assert q["recall_halluc"] == 1.0 and q["recall_wrong"] == 0.0 and q["recall_loose"] == 0.0


def test_find_noise_log(tmp_path):
    (tmp_path / "images" / "train").mkdir(parents=True)
    assert find_noise_log(tmp_path / "images" / "train") is None
    (tmp_path / "noise.json").write_text("{}")
    assert find_noise_log(tmp_path / "images" / "train") == tmp_path / "noise.json"


def test_selection_quality_of_a_given_verdict():
    # the selection's own verdict (e.g. class-median ranking or drop_rule=both) replaces the top-rate share
    loss = np.array([0.1, 0.9, 0.8, 0.2, np.nan, 0.7])
    tags = ["clean", "halluc", "clean", "loose+wrong", "wrong", "wrong"]
    dropped = np.array([False, False, False, True, False, True])  # boxes 3 and 5: both noisy
    q = selection_quality(loss, tags, 0.4, dropped)
    assert q["precision"] == 1.0 and q["recall"] == 0.5  # 2 of the 4 noisy boxes
    assert q["recall_wrong"] == pytest.approx(2 / 3) and q["recall_halluc"] == 0.0 and q["recall_loose"] == 1.0
    assert q["auroc"] == selection_quality(loss, tags, 0.4)["auroc"]  # the ranking's AUROC does not depend on it


def test_pool_quality_counts_each_missed_object_once_and_by_class():
    from yolov5_coteach.instrument import pool_quality

    missed = {"a": [[0, 0.5, 0.5, 0.2, 0.2], [1, 0.2, 0.2, 0.1, 0.1]], "b": [[2, 0.8, 0.8, 0.1, 0.1]], "c": []}
    pool = {"a": np.array([[0.0, 0.5, 0.5, 0.2, 0.2],     # hit
                           [0.0, 0.51, 0.5, 0.2, 0.2],    # the same object again: not a second hit
                           [2.0, 0.2, 0.2, 0.1, 0.1]]),   # right place, wrong class
            "c": np.array([[1.0, 0.5, 0.5, 0.3, 0.3]])}   # nothing missed in c
    q = pool_quality(pool, missed)
    assert q == {"pool_boxes": 4.0, "pool_precision": 0.25, "pool_recall": 1 / 3}
    assert pool_quality({}, missed) == {"pool_boxes": 0.0, "pool_precision": 0.0, "pool_recall": 0.0}
