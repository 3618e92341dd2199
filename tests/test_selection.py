import torch

from yolov5_coteach.selection import aggregate_per_object, select_images, select_objects, select_small_loss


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


def test_aggregate_per_object():
    loss = torch.tensor([1.0, 3.0, 5.0, 2.0])
    idx = torch.tensor([0, 0, 2, 2])
    mean, has = aggregate_per_object(loss, idx, 3, "mean")
    assert mean.tolist() == [2.0, 0.0, 3.5] and has.tolist() == [True, False, True]  # (1+3)/2, -, (5+2)/2
    assert aggregate_per_object(loss, idx, 3, "min")[0].tolist() == [1.0, 0.0, 2.0]
    assert aggregate_per_object(loss, idx, 3, "max")[0].tolist() == [3.0, 0.0, 5.0]
    assert aggregate_per_object(loss, idx, 3, "sum")[0].tolist() == [4.0, 0.0, 7.0]


def test_select_objects_drops_whole_boxes():
    # object 0: anchors 0.1, 0.2 (mean 0.15); object 1: 0.05, 3.0 (mean 1.525); object 2: 0.4.
    # rate 0.34 -> k = ceil(0.66 * 3) = 2 objects kept: 0 and 2; both anchors of object 1 dropped, even its 0.05.
    loss = torch.tensor([0.1, 0.05, 0.2, 3.0, 0.4])
    idx = torch.tensor([0, 1, 0, 1, 2])
    assert select_objects(loss, idx, 3, 0.34).tolist() == [True, False, True, False, True]


def test_select_images_keeps_images_without_positives():
    # image 0 mean 0.2, image 1 mean 2.0, image 2 has no positives (always kept), image 3 mean 0.5.
    # 3 candidates, rate 0.34 -> keep ceil(0.66 * 3) = 2 -> drop image 1.
    loss = torch.tensor([0.1, 0.3, 2.0, 0.5])
    idx = torch.tensor([0, 0, 1, 3])
    assert select_images(loss, idx, 4, 0.34).tolist() == [True, False, True, True]
