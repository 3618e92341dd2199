"""score_target=object: the per-object label-fit factor of the score targets (pure function, then both heads)."""

from types import SimpleNamespace

import pytest
import torch

from tests.test_loss import decoded_and_assigned, make_batch, make_model
from yolov5_coteach.config import CoTeachConfig
from yolov5_coteach.pair import CoTeachPair
from yolov5_coteach.score_target import object_level_factors


def object_level_scores(q, rows, n):
    return q * object_level_factors(q, rows, n)


def _object_max(q, rows, n):
    return torch.zeros(n).scatter_reduce(0, rows, q, reduce="amax", include_self=False)


def test_object_level_scores_by_hand():
    # object 0: targets 0.9, 0.3 (a label the detections fit); object 1: 0.3, 0.15 (a loose label); object 2: none
    q = torch.tensor([0.9, 0.3, 0.3, 0.15])
    rows = torch.tensor([0, 0, 1, 1])
    out = object_level_scores(q, rows, 3)
    # factors 0.9 and 0.3, mean 0.6: object 0 -> 0.6, 0.2; object 1 -> 0.6, 0.3
    assert torch.allclose(out, torch.tensor([0.6, 0.2, 0.6, 0.3]))
    assert torch.allclose(_object_max(out, rows, 3)[:2], torch.tensor([0.6, 0.6]))  # same best target per object


def test_object_level_scores_edge_cases():
    assert object_level_scores(torch.zeros(0), torch.zeros(0, dtype=torch.long), 2).numel() == 0
    # a tiny best target (an untrained model's) is scaled like any other, no floor distorts it
    q = torch.tensor([1e-10, 5e-11, 0.4])
    assert torch.allclose(object_level_scores(q, torch.tensor([0, 0, 1]), 2), torch.tensor([0.2, 0.1, 0.2]))
    # an object whose targets are all 0 stays 0 and does not pull the mean down
    out = object_level_scores(torch.tensor([0.0, 0.0, 0.6]), torch.tensor([0, 0, 2]), 3)
    assert torch.allclose(out, torch.tensor([0.0, 0.0, 0.6]))
    assert torch.equal(object_level_scores(torch.zeros(2), torch.tensor([0, 1]), 2), torch.zeros(2))
    # one object: unchanged (its factor is the mean)
    q = torch.tensor([0.5, 0.25])
    assert torch.allclose(object_level_scores(q, torch.tensor([1, 1]), 2), q)


def test_anchor_free_class_targets_and_untouched_box_terms():
    model, fam, batch, d, a = decoded_and_assigned()
    base, base_items = fam.masked_loss(d, a)
    fam.score_target = "object"
    ts = fam.class_targets(a)
    q, new = a.target_scores[a.fg].sum(-1), ts[a.fg].sum(-1)
    rows, n = a.fg_rows, a.n_targets
    m_old, m_new = _object_max(q, rows, n), _object_max(new, rows, n)
    has = m_old > 0
    assert has.sum() >= 2 and not torch.allclose(m_old[has], m_old[has][0])  # objects whose labels fit differently
    assert torch.allclose(m_new[has], m_old[has].mean().expand(int(has.sum())))  # each object's best: the mean
    assert torch.allclose(new / m_new[rows], q / m_old[rows], atol=1e-6)  # the ranking among an object's positives is kept
    assert torch.equal(ts.argmax(-1)[a.fg], a.target_scores.argmax(-1)[a.fg])  # the class is the label's
    assert torch.equal(ts[~a.fg], a.target_scores[~a.fg])  # background untouched
    loss, _ = fam.masked_loss(d, a)
    assert loss[0] == base[0] and loss[2] == base[2]  # box regression and its weights unchanged
    assert loss[1] != base[1]


def test_the_criterion_gives_both_models_the_setting_and_plain_training_too():
    f, g = make_model(0), make_model(1)
    crit = CoTeachPair(f, g, CoTeachConfig(score_target="object")).init_criterion()
    assert crit.loss_f.score_target == crit.loss_g.score_target == "object"
    plain = CoTeachPair(make_model(0), None, CoTeachConfig(coteach_mode="none", score_target="object"))
    assert plain.init_criterion().loss_f.score_target == "object"
    assert CoTeachPair(make_model(0), None, CoTeachConfig(coteach_mode="none")).init_criterion().loss_f.score_target \
        == "iou"
    with pytest.raises(ValueError, match="score_target"):
        CoTeachConfig(score_target="label")
    # a pair trains with it: finite loss, gradient to both models
    pair = CoTeachPair(f, g, CoTeachConfig(score_target="object", noise_rate=0.3))
    pair.rate = 0.3
    loss, _ = pair.loss(make_batch())
    loss.sum().backward()
    assert torch.isfinite(loss).all() and all(p.grad is not None for p in (f.model[-1].parameters().__next__(),
                                                                              g.model[-1].parameters().__next__()))


def test_anchor_head_objectness_targets():
    from yolov5_coteach.anchor import AnchorDetectionModel
    from yolov5_coteach.anchor.loss import AnchorLoss

    torch.manual_seed(0)
    model = AnchorDetectionModel("yolov5n-anchor.yaml", nc=3, verbose=False)
    model.args = SimpleNamespace(box=0.05, cls=0.3, imgsz=64)
    t = torch.tensor([(0, 0, 0.50, 0.50, 0.30, 0.40), (0, 2, 0.25, 0.40, 0.20, 0.20), (1, 1, 0.60, 0.40, 0.70, 0.60)])
    batch = {"batch_idx": t[:, 0], "cls": t[:, 1:2], "bboxes": t[:, 2:], "img": torch.rand(2, 3, 64, 64)}
    preds = model(batch["img"])
    fam = AnchorLoss(model)
    a = fam.assign(preds, batch)
    base, _ = fam.masked_loss(preds, a)
    sizes = [ix[0].shape[0] for ix in a.pos.indices]
    kept = torch.ones(sum(sizes), dtype=torch.bool)
    scales = torch.cat(fam._object_scales(preds, a, kept, sizes))
    iou = torch.cat([fam.pred_iou(ps, a.pos.anchors[i], a.pos.tbox[i]).detach().clamp(0)
                     for i, _, ps in fam._level_preds(preds, a)])
    rows = torch.cat(a.pos.rows)
    m_old, m_new = _object_max(iou, rows, 3), _object_max(iou * scales, rows, 3)
    assert torch.allclose(m_new, m_old.mean().expand(3), atol=1e-6)  # every object's best objectness target: the mean
    fam.score_target = "object"
    loss, _ = fam.masked_loss(preds, a)
    assert loss[0] == base[0] and loss[2] == base[2]  # box and class terms unchanged
    assert loss[1] != base[1]
