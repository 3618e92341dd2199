"""Pseudo-box mining: the pure pieces by hand, both families' detections against their own decoding, the criterion."""

import torch

from yolov5_coteach.mining import agreed_unlabelled, append_targets, mine_batch, top_detections


def test_agreement_label_overlap_and_one_g_box_per_mined_box():
    # f: A (class 0) at [0.1, 0.1, 0.3, 0.3]; B (class 0) on a label; C (class 1) twice near the same spot
    f = torch.tensor([[0.1, 0.1, 0.3, 0.3, 0.9, 0.0], [0.5, 0.5, 0.7, 0.7, 0.9, 0.0],
                      [0.6, 0.0, 0.8, 0.2, 0.8, 1.0], [0.61, 0.0, 0.8, 0.2, 0.7, 1.0]])
    g = torch.tensor([[0.1, 0.1, 0.3, 0.32, 0.6, 0.0], [0.5, 0.5, 0.7, 0.7, 0.9, 0.0], [0.6, 0.0, 0.8, 0.2, 0.9, 1.0]])
    labels = torch.tensor([[0.5, 0.5, 0.72, 0.7]])  # covers B (IoU 0.91)
    out = agreed_unlabelled(f, g, labels)
    assert out[:, 0].tolist() == [0.0, 1.0]  # A and the first C; B is labelled; the second C finds g's C used
    assert torch.allclose(out[0, 1:], torch.tensor([0.1, 0.1, 0.3, 0.31]))  # the mean of f's and g's boxes
    # g sees A as another class: not agreed
    g2 = g.clone()
    g2[0, 5] = 1.0
    assert agreed_unlabelled(f[:1], g2[:1], labels).shape == (0, 5)


def test_nothing_is_mined_inside_an_ignore_region():
    f = torch.tensor([[0.1, 0.1, 0.3, 0.3, 0.9, 0.0]])
    batch = {"batch_idx": torch.zeros(0), "cls": torch.zeros(0, 1), "bboxes": torch.zeros(0, 4),
             "ignore_bboxes": torch.tensor([[0.2, 0.2, 0.3, 0.3]]), "ignore_batch_idx": torch.tensor([0.0])}
    det = torch.zeros(2, 1, 5)
    det[:, 0] = torch.tensor([0.1, 0.1, 0.3, 0.3, 0.9])  # the same object in both images; image 0 has the region
    out, n = mine_batch(batch, det, det.clone(), 0.5)
    assert n == 1 and out["batch_idx"].tolist() == [1.0]
    # an ignore-band region (class -2: the teacher half-saw something there) is no bar: both images are mined
    _, n = mine_batch({**batch, "ignore_kind": torch.tensor([-2])}, det, det.clone(), 0.5)
    assert n == 2
    _, n = mine_batch({**batch, "ignore_kind": torch.tensor([-1])}, det, det.clone(), 0.5)
    assert n == 1
    assert agreed_unlabelled(f, f, torch.zeros(0, 4), regions=torch.tensor([[0.5, 0.5, 0.9, 0.9]])).shape == (1, 5)


def test_top_detections_threshold_and_nms():
    boxes = torch.tensor([[0.0, 0.0, 0.2, 0.2], [0.0, 0.0, 0.2, 0.21], [0.0, 0.0, 0.2, 0.2], [0.5, 0.5, 0.6, 0.6]])
    scores = torch.tensor([[0.9, 0.1], [0.8, 0.1], [0.1, 0.7], [0.3, 0.2]])
    d = top_detections(boxes, scores, 0.5)
    # the duplicate of class 0 is suppressed, class 1 on the same spot is kept (per-class NMS), 0.3 is below conf
    assert d[:, 5].tolist() == [0.0, 1.0] and torch.allclose(d[:, 4], torch.tensor([0.9, 0.7]))


def test_append_targets_keeps_rows_grouped_by_image():
    batch = {"batch_idx": torch.tensor([0.0, 0.0, 2.0]), "cls": torch.tensor([[1.0], [2.0], [0.0]]),
             "bboxes": torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.3, 0.3, 0.2, 0.2], [0.5, 0.5, 0.4, 0.4]]), "img": 7}
    mined = [torch.zeros(0, 5), torch.tensor([[2.0, 0.0, 0.0, 0.2, 0.4]]), torch.tensor([[1.0, 0.6, 0.6, 1.0, 1.0]])]
    out = append_targets(batch, mined)
    assert out["batch_idx"].tolist() == [0.0, 0.0, 1.0, 2.0, 2.0]
    assert out["cls"].view(-1).tolist() == [1.0, 2.0, 2.0, 0.0, 1.0]
    assert torch.allclose(out["bboxes"][2], torch.tensor([0.1, 0.2, 0.2, 0.4]))  # xyxy -> xywh
    assert torch.allclose(out["bboxes"][4], torch.tensor([0.8, 0.8, 0.4, 0.4]))
    assert out["img"] == 7 and batch["cls"].shape == (3, 1)  # other keys carried, the input untouched
    assert append_targets(batch, [torch.zeros(0, 5)] * 3) is batch
    # with the selection memory's box ids, a mined box gets id -1 and every label keeps its own
    out = append_targets({**batch, "box_id": torch.tensor([4, 5, 9])}, mined)
    assert out["box_id"].tolist() == [4, 5, -1, 9, -1]


def test_mine_batch_counts_and_adds():
    batch = {"batch_idx": torch.tensor([0.0]), "cls": torch.tensor([[0.0]]), "bboxes": torch.tensor([[0.5, 0.5, 0.2, 0.2]])}
    det = torch.zeros(2, 3, 6)  # 2 images x 3 anchors: xyxy + 2 class scores
    det[1, 0] = torch.tensor([0.1, 0.1, 0.3, 0.3, 0.1, 0.9])  # an unlabelled class-1 object in image 1
    det[0, 0] = torch.tensor([0.4, 0.4, 0.6, 0.6, 0.9, 0.0])  # image 0's labelled object
    out, n = mine_batch(batch, det, det.clone(), 0.5)
    assert n == 1 and out["batch_idx"].tolist() == [0.0, 1.0] and out["cls"].view(-1).tolist() == [0.0, 1.0]
    assert mine_batch(batch, det, det.clone(), 0.95)[1] == 0


def test_anchor_free_detections_are_its_decoded_boxes():
    from tests.test_loss import decoded_and_assigned

    _, fam, batch, d, a = decoded_and_assigned()
    det = fam.detections(d)
    boxes, prob = fam.peer_boxes(d, a, batch)
    assert torch.allclose(det[a.fg][:, :4], boxes)
    labels = batch["cls"].view(-1).long()[a.fg_rows]
    assert torch.allclose(det[a.fg][:, 4:].gather(1, labels[:, None]).view(-1), prob)


def test_anchor_head_detections_match_its_inference_output():
    from tests.test_anchor import IMGSZ, _model
    from yolov5_coteach.anchor.loss import AnchorLoss
    from yolov5_coteach.compat import xywh2xyxy

    model = _model(3)
    fam = AnchorLoss(model)
    model.eval()
    with torch.no_grad():
        y, raw = model(torch.rand(2, 3, IMGSZ, IMGSZ))
    det = fam.detections(raw)
    ref = y.permute(0, 2, 1)  # (B, N, 4 + nc): xywh pixels, class × objectness
    assert torch.allclose(det[..., :4] * IMGSZ, xywh2xyxy(ref[..., :4]), atol=1e-3)
    assert torch.allclose(det[..., 4:], ref[..., 4:], atol=1e-6)


class _Fam:
    """A family whose detections are fixed and whose assign records the batch it gets."""

    has_objectness = False
    loss_names = ("box_loss", "cls_loss", "dfl_loss")

    def __init__(self, det):
        self.det, self.batches = det, []

    def decode(self, preds):
        return None

    def detections(self, d):
        return self.det

    def assign(self, d, batch):
        from yolov5_coteach.loss import Assignment

        self.batches.append(batch)
        n = batch["cls"].shape[0]
        fg = torch.zeros(2, 3, dtype=torch.bool)
        return Assignment(fg, torch.full((2, 3), -1), torch.zeros(2, 3, 4), torch.zeros(2, 3, 2), n)

    def selection_terms(self, d, a, batch, signal):
        return {"box": torch.zeros(0), "cls": torch.zeros(0)}

    def masked_loss(self, d, a, keep=None, ignore=None):
        return torch.zeros(3), dict(zip(self.loss_names, torch.zeros(3)))


def test_criterion_mines_for_both_models_once_the_rate_is_on():
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion

    det = torch.zeros(2, 3, 6)
    det[1, 0] = torch.tensor([0.1, 0.1, 0.3, 0.3, 0.1, 0.9])
    batch = {"batch_idx": torch.tensor([0.0]), "cls": torch.tensor([[0.0]]), "bboxes": torch.tensor([[0.5, 0.5, 0.2, 0.2]])}
    f, g = _Fam(det), _Fam(det.clone())
    crit = CoTeachCriterion(f, g, CoTeachConfig(mine_conf=0.5, class_correct=0.0))
    crit.rate = 0.0
    crit(None, None, batch)
    assert f.batches[-1]["cls"].shape[0] == 1 and crit.mined == 0  # rate 0: nothing mined yet
    crit.rate = 0.1
    crit(None, None, batch)
    assert f.batches[-1]["cls"].shape[0] == 2 and g.batches[-1]["cls"].shape[0] == 2 and crit.mined == 1


def test_pool_streaks_by_class_and_overlap_and_forgets_what_a_pass_misses():
    from yolov5_coteach.mining import pooled_boxes, update_pool

    empty = torch.zeros(0, 6)
    car, sign = [0.0, 0.1, 0.1, 0.3, 0.3], [2.0, 0.6, 0.6, 0.8, 0.8]
    p1 = update_pool(empty, torch.tensor([car, sign]))
    assert p1[:, 5].tolist() == [1.0, 1.0] and pooled_boxes(p1, 2).shape == (0, 5)
    # pass 2: the car again, shifted (IoU 0.82), the sign as class 1 (another class: a new candidate, the sign's streak ends)
    car2 = [0.0, 0.1, 0.12, 0.3, 0.32]
    p2 = update_pool(p1, torch.tensor([car2, [1.0, 0.6, 0.6, 0.8, 0.8]]))
    assert p2[:, [0, 5]].tolist() == [[0.0, 2.0], [1.0, 1.0]]
    assert torch.allclose(p2[0, 1:5], torch.tensor(car2[1:]))  # the candidate takes this pass's box
    assert pooled_boxes(p2, 2)[:, 0].tolist() == [0.0]
    # two found boxes on one candidate: only the better overlap continues it
    p3 = update_pool(p2, torch.tensor([[0.0, 0.3, 0.3, 0.5, 0.5], car2]))
    assert p3[:, 5].tolist() == [1.0, 3.0]
    # a pass that misses the car drops it whatever its streak
    assert update_pool(p3, torch.zeros(0, 5)).shape == (0, 6)
    # a found box under the IoU: a new candidate
    assert update_pool(p1[:1], torch.tensor([[0.0, 0.2, 0.2, 0.4, 0.4]]))[:, 5].tolist() == [1.0]


def test_pooled_boxes_join_an_images_labels_with_no_box_id(tiny_demo):
    import numpy as np
    from conftest import augment_free_train_set

    ds = augment_free_train_set(tiny_demo, 4)
    n_ids = ds.enable_box_ids()
    f = ds.labels[0]["im_file"]
    n0 = len(ds.labels[0]["cls"])
    ds.mined_pool = {f: np.array([[2.0, 0.2, 0.3, 0.1, 0.1]], np.float32)}
    lb = ds.get_image_and_label(0)
    assert lb["cls"].shape == (n0 + 1, 2)  # class + box id
    assert lb["cls"][-1].tolist() == [2.0, -1.0] and lb["cls"][:n0, 1].tolist() == list(range(n0))
    assert np.allclose(lb["instances"].bboxes[-1], [0.2, 0.3, 0.1, 0.1])  # normalised xywh, as the labels
    out = ds[0]  # through the (here neutral) augmentations to the collated format
    assert out["cls"].shape == (n0 + 1, 2) and np.allclose(out["bboxes"][-1].numpy(), [0.2, 0.3, 0.1, 0.1], atol=0.02)
    assert len(ds.labels[0]["cls"]) == n0 and n_ids == sum(len(x["cls"]) for x in ds.labels)  # labels untouched
    assert len(ds.get_image_and_label(1)["cls"]) == len(ds.labels[1]["cls"])  # other images: nothing added
