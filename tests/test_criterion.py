"""The criterion's peer masking with fake loss families: f is trained on what g finds clean, and vice versa."""

import torch

from yolov5_coteach.config import CoTeachConfig
from yolov5_coteach.criterion import CoTeachCriterion
from yolov5_coteach.loss import Assignment


class FakeFamily:
    """Two images x 4 anchors; positives at fixed places; 'cls' term = a table chosen per judge."""

    has_objectness = False
    loss_names = ("box_loss", "cls_loss", "dfl_loss")

    def __init__(self, opinion, box=None):
        self.opinion = opinion  # (M,) cls loss this model gives to ANY assignment's positives
        self.box = torch.zeros(4) if box is None else box  # (M,) its box loss
        self.seen = None

    def decode(self, preds):
        class D:
            pred_scores = torch.zeros(2, 4, 3)

        return D()

    def assign(self, d, batch):
        fg = torch.tensor([[True, True, False, False], [True, False, True, False]])
        rows = torch.tensor([[0, 1, -1, -1], [2, -1, 3, -1]])
        return Assignment(fg, rows, torch.zeros(2, 4, 4), torch.zeros(2, 4, 3), 4)

    def selection_terms(self, d, a, batch, signal):
        return {"box": self.box.clone(), "cls": self.opinion.clone(), "dfl": torch.zeros(4)}

    def masked_loss(self, d, a, keep=None, ignore=None):
        self.seen = (keep, ignore)
        return torch.zeros(3), dict(zip(self.loss_names, torch.zeros(3)))


def test_each_model_is_masked_by_its_peer():
    f = FakeFamily(torch.tensor([0.0, 0.0, 0.0, 5.0]))  # f thinks object 3 is noisy
    g = FakeFamily(torch.tensor([5.0, 0.0, 0.0, 0.0]))  # g thinks object 0 is noisy
    crit = CoTeachCriterion(f, g, CoTeachConfig(select="anchor"))
    crit.rate = 0.25  # 4 positives -> keep ceil(3) = 3
    _, items = crit(None, None, {})
    keep_f, _ = f.seen
    keep_g, _ = g.seen
    # f drops what g finds noisy (object 0, at image 0 anchor 0); g drops what f finds noisy (object 3)
    assert keep_f.tolist() == [[False, True, False, False], [True, False, True, False]]
    assert keep_g.tolist() == [[True, True, False, False], [True, False, False, False]]
    assert float(items["keep_f"]) == 0.75


def test_per_image_mode_ignores_whole_images():
    f = FakeFamily(torch.tensor([0.0, 0.0, 0.0, 0.0]))
    g = FakeFamily(torch.tensor([4.0, 4.0, 0.0, 0.0]))  # g: image 0 is noisy (mean 4 vs 0)
    crit = CoTeachCriterion(f, g, CoTeachConfig(coteach_mode="per-image"))
    crit.rate = 0.5  # 2 images -> keep 1
    crit(None, None, {})
    keep_f, ignore_f = f.seen
    assert ignore_f.tolist() == [[True] * 4, [False] * 4]  # background of a dropped image is ignored too
    assert keep_f.tolist() == [[False] * 4, [True, False, True, False]]


def test_rate_zero_drops_nothing():
    f, g = FakeFamily(torch.rand(4)), FakeFamily(torch.rand(4))
    crit = CoTeachCriterion(f, g, CoTeachConfig())
    crit.rate = 0.0
    crit(None, None, {})
    assert f.seen == (None, None) and g.seen == (None, None)


def test_max_rank_drops_box_and_class_outliers_where_the_lambda_sum_keeps_one():
    # g's view of f's 4 objects (one anchor each): object 1 has a bad box, object 2 a bad class.
    box = torch.tensor([0.1, 0.9, 0.2, 0.3])  # ranks 0, 1, 1/3, 2/3
    cls = torch.tensor([0.0, 0.1, 0.3, 0.25])  # ranks 0, 1/3, 1, 2/3 -> worse rank 0, 1, 1, 2/3
    f, g = FakeFamily(torch.zeros(4)), FakeFamily(cls, box)
    crit = CoTeachCriterion(f, g, CoTeachConfig(select_combine="max-rank", object_reduce="min"))
    crit.rate = 0.5  # keep 2 of 4 objects
    crit(None, None, {})
    assert f.seen[0].tolist() == [[True, False, False, False], [False, False, True, False]]  # objects 0 and 3
    # the paper's sum 0.05*box + 0.3*cls = 0.005, 0.075, 0.1, 0.09 keeps objects 0 and 1: the bad box stays in
    crit = CoTeachCriterion(f, g, CoTeachConfig(select_combine="sum"))
    crit.rate = 0.5
    crit(None, None, {})
    assert f.seen[0].tolist() == [[True, True, False, False], [False, False, False, False]]
