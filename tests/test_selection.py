import pytest
import torch

from yolov5_coteach.selection import (
    aggregate_per_object,
    candidate_scores,
    normalized_rank,
    select_small_loss,
    select_small_loss_per_group,
    center_per_group,
)


def test_select_small_loss_global_over_batch():
    # 2 images x 3 anchors; valid = positives. Valid losses: 0.9, 0.1, 0.5, 0.3 (4 positives).
    # rate 0.25 -> k = ceil(0.75 * 4) = 3: keep 0.1, 0.3, 0.5 and drop 0.9 — ranked over the whole batch.
    loss = torch.tensor([[0.9, 0.1, 7.0], [0.5, 0.0, 0.3]])
    valid = torch.tensor([[True, True, False], [True, False, True]])
    keep = select_small_loss(loss, 0.25, valid)
    assert keep.tolist() == [[False, True, False], [True, False, True]]


def test_select_small_loss_rate_zero_keeps_all_valid():
    loss = torch.rand(4, 5)
    valid = loss > 0.5
    assert torch.equal(select_small_loss(loss, 0.0, valid), valid)


def test_select_small_loss_nan_is_dropped_first():
    keep = select_small_loss(torch.tensor([float("nan"), 0.2, 0.1]), 0.34)  # k = ceil(0.66*3) = 2
    assert keep.tolist() == [False, True, True]


def test_select_small_loss_empty():
    assert select_small_loss(torch.zeros(0), 0.5).numel() == 0


def test_select_small_loss_per_group_by_hand():
    # group 0: valid losses 0.1, 0.9, 0.5 -> keep ceil(0.6 * 3) = 2 (0.1, 0.5); group 1: 3.0, 4.0 -> keep
    # ceil(0.6 * 2) = 2 (both); group 2: one entry -> kept (a candidate is always kept); entry 3 invalid.
    # One global ranking (k = ceil(0.6 * 6 valid) = 4) would drop both of group 1 instead.
    loss = torch.tensor([0.1, 0.9, 0.5, 0.0, 3.0, 4.0, 0.2])
    valid = torch.tensor([True, True, True, False, True, True, True])
    groups = torch.tensor([0, 0, 0, 0, 1, 1, 2])
    keep = select_small_loss_per_group(loss, 0.4, valid, groups)
    assert keep.tolist() == [True, False, True, False, True, True, True]
    assert select_small_loss(loss, 0.4, valid).tolist() == [True, True, True, False, False, False, True]
    assert torch.equal(select_small_loss_per_group(loss, 0.4, valid, None), select_small_loss(loss, 0.4, valid))


def test_center_per_group_by_hand():
    # group 0 (4 valid): 1, 2, 4, 8 -> torch's median is the lower middle value, 2 -> 0.5, 1, 2, 4;
    # group 1 has 2 valid entries (< min_count 3): divided by the median of all valid ones (1, 2, 4, 4, 6, 8 -> 4);
    # entry 6 is not valid (unchanged), entry 7 NaN (stays NaN, ranked noisiest by select_small_loss)
    loss = torch.tensor([1.0, 2.0, 4.0, 8.0, 6.0, 4.0, 7.0, float("nan")])
    valid = torch.tensor([True, True, True, True, True, True, False, True])
    groups = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
    out = center_per_group(loss, valid, groups, min_count=3)
    assert out[:6].tolist() == [0.5, 1.0, 2.0, 4.0, 1.5, 1.0]
    assert out[6] == 7.0 and out[7].isnan()
    # no groups: everything over the overall median
    assert center_per_group(loss, valid)[:6].tolist() == [0.25, 0.5, 1.0, 2.0, 1.5, 1.0]
    assert center_per_group(torch.zeros(0)).numel() == 0


def test_aggregate_per_object():
    loss = torch.tensor([1.0, 3.0, 5.0, 2.0])
    idx = torch.tensor([0, 0, 2, 2])
    mean, has = aggregate_per_object(loss, idx, 3, "mean")
    assert mean.tolist() == [2.0, 0.0, 3.5] and has.tolist() == [True, False, True]  # (1+3)/2, -, (5+2)/2
    assert aggregate_per_object(loss, idx, 3, "min")[0].tolist() == [1.0, 0.0, 2.0]
    assert aggregate_per_object(loss, idx, 3, "max")[0].tolist() == [3.0, 0.0, 5.0]
    assert aggregate_per_object(loss, idx, 3, "sum")[0].tolist() == [4.0, 0.0, 7.0]


def test_object_selection_drops_whole_boxes():
    # object 0: anchors 0.1, 0.2 (mean 0.15); object 1: 0.05, 3.0 (mean 1.525); object 2: 0.4.
    # rate 0.34 -> k = ceil(0.66 * 3) = 2 objects kept: 0 and 2; both anchors of object 1 dropped, even its 0.05.
    loss = torch.tensor([0.1, 0.05, 0.2, 3.0, 0.4])
    idx = torch.tensor([0, 1, 0, 1, 2])
    score, has = candidate_scores({"box": loss}, {"box": 1.0}, idx, 3)
    assert torch.allclose(score, torch.tensor([0.15, 1.525, 0.4]))
    assert select_small_loss(score, 0.34, valid=has)[idx].tolist() == [True, False, True, False, True]


def test_image_selection_skips_images_without_positives():
    # image 0 mean 0.2, image 1 mean 2.0, image 2 has no positives (not a candidate), image 3 mean 0.5.
    # 3 candidates, rate 0.34 -> keep ceil(0.66 * 3) = 2 -> drop image 1.
    loss = torch.tensor([0.1, 0.3, 2.0, 0.5])
    idx = torch.tensor([0, 0, 1, 3])
    score, has = candidate_scores({"cls": loss}, {"cls": 1.0}, idx, 4)
    assert has.tolist() == [True, True, False, True]
    assert select_small_loss(score, 0.34, valid=has).tolist() == [True, False, False, True]


def test_sum_combine_weights_terms_after_aggregation():
    # object 0: box (0.2+0.4)/2 = 0.3, cls (1+3)/2 = 2 -> 0.05*0.3 + 0.3*2 = 0.615 ; object 1: 0.05*1 + 0.3*0 = 0.05
    t = {"box": torch.tensor([0.2, 0.4, 1.0]), "cls": torch.tensor([1.0, 3.0, 0.0])}
    score, _ = candidate_scores(t, {"box": 0.05, "cls": 0.3}, torch.tensor([0, 0, 1]), 2)
    assert torch.allclose(score, torch.tensor([0.615, 0.05]))
    # min over anchors per term: box 0.2, cls 1 -> 0.01 + 0.3 = 0.31
    assert torch.allclose(candidate_scores(t, {"box": 0.05, "cls": 0.3}, torch.tensor([0, 0, 1]), 2, "min")[0][0],
                          torch.tensor(0.31))


def test_normalized_rank():
    assert torch.allclose(normalized_rank(torch.tensor([0.3, 0.1, 0.9, 0.5])), torch.tensor([1 / 3, 0.0, 1.0, 2 / 3]))
    # ties by position; NaN ranks largest; invalid entries get 0 and do not count
    r = normalized_rank(torch.tensor([0.2, float("nan"), 0.2, 7.0]), torch.tensor([True, True, True, False]))
    assert r.tolist() == [0.0, 1.0, 0.5, 0.0]
    assert normalized_rank(torch.tensor([4.0])).tolist() == [0.0]


def test_max_rank_combine_flags_either_term():
    # box ranks 0, 1, .5 ; cls ranks 1, 0, .5 -> max 1, 1, .5: each of the first two is bad in one term.
    t = {"box": torch.tensor([0.1, 0.5, 0.3]), "cls": torch.tensor([0.9, 0.1, 0.2])}
    score, has = candidate_scores(t, {"box": 0.05, "cls": 0.3}, combine="max-rank")
    assert score.tolist() == [1.0, 1.0, 0.5] and has.all()
    # keep ceil(2/3 * 3) = 2: object 2 (0.5), then the tie 0 vs 1 goes to position 0
    assert select_small_loss(score, 1 / 3).tolist() == [True, False, True]
    # the λ-sum (0.275, 0.055, 0.075) drops 0 only: its class term dominates, box outlier 1 is kept
    s_sum, _ = candidate_scores(t, {"box": 0.05, "cls": 0.3})
    assert torch.allclose(s_sum, torch.tensor([0.275, 0.055, 0.075]))
    assert select_small_loss(s_sum, 1 / 3).tolist() == [False, True, True]
    # per object: each term reduced over the object's anchors first, then ranked among objects
    t2 = {"box": torch.tensor([0.1, 0.9, 0.5, 0.4]), "cls": torch.tensor([0.0, 0.0, 2.0, 0.1])}
    s2, _ = candidate_scores(t2, {"box": 1.0, "cls": 1.0}, torch.tensor([0, 0, 1, 2]), 3, "min", "max-rank")
    # min box per object 0.1, 0.5, 0.4 -> ranks 0, 1, .5 ; min cls 0, 2, .1 -> ranks 0, 1, .5
    assert s2.tolist() == [0.0, 1.0, 0.5]
    with pytest.raises(ValueError, match="combine"):
        candidate_scores(t, {"box": 1.0}, combine="vote")
