"""The loss adapter on a tiny model with a synthetic batch (STYLE.md §12, layer 2)."""

import pytest
import torch

from yolov5_coteach.compat import DetectionModel, get_cfg, v8DetectionLoss
from yolov5_coteach.config import CoTeachConfig
from yolov5_coteach.criterion import CoTeachCriterion
from yolov5_coteach.selection import candidate_scores
from yolov5_coteach.loss import AnchorFreeLoss, target_rows
from yolov5_coteach.pair import CoTeachPair


def make_model(seed=0, cfg="yolov5n.yaml", nc=3):
    torch.manual_seed(seed)
    m = DetectionModel(cfg, nc=nc, verbose=False)
    m.args = get_cfg()
    return m.train()


def make_batch(bs=2):
    torch.manual_seed(1)
    return {
        "img": torch.rand(bs, 3, 64, 64),
        "batch_idx": torch.tensor([0.0, 0.0, 1.0, 1.0]),
        "cls": torch.tensor([[0.0], [2.0], [1.0], [1.0]]),
        "bboxes": torch.tensor([[0.3, 0.3, 0.3, 0.4], [0.7, 0.6, 0.3, 0.3], [0.5, 0.5, 0.5, 0.5], [0.2, 0.8, 0.2, 0.2]]),
    }


def decoded_and_assigned(seed=0):
    """A tiny anchor-free model on ``make_batch()``: (model, family, batch, decoded output, assignment)."""
    from yolov5_coteach.loss import AnchorFreeLoss

    model = make_model(seed)
    fam = AnchorFreeLoss(model)
    batch = make_batch()
    d = fam.decode(model(batch["img"]))
    return model, fam, batch, d, fam.assign(d, batch)


@pytest.fixture(scope="module")
def model():
    return make_model(0)


def test_nothing_dropped_equals_upstream_exactly(model):
    batch = make_batch()
    preds = model(batch["img"])
    up_loss, up_items = v8DetectionLoss(model)(preds, batch)
    ours, items = AnchorFreeLoss(model)(preds, batch)
    assert torch.equal(up_loss, ours)
    assert {k: float(v) for k, v in up_items.items()} == {k: float(v) for k, v in items.items()}


def test_pair_at_rate_zero_equals_upstream_for_each_model():
    f, g = make_model(0), make_model(1)
    batch = make_batch()
    # without the pair's default missed-object prior, which moves the positives' targets by design (test_missing.py)
    pair = CoTeachPair(f, g, CoTeachConfig(noise_rate=0.3, miss_rate=0))
    pair.rate = 0.0
    loss, items = pair(batch)
    up_f = v8DetectionLoss(f)(f(batch["img"]), batch)[0]
    up_g = v8DetectionLoss(g)(g(batch["img"]), batch)[0]
    assert torch.allclose(loss[:3], up_f) and torch.allclose(loss[3:], up_g)
    assert float(items["keep_f"]) == 1.0 and float(items["keep_g"]) == 1.0


def test_rows_map_positives_to_their_target(model):
    batch = make_batch()
    fam = AnchorFreeLoss(model)
    a = fam.assign(fam.decode(model(batch["img"])), batch)
    assert a.fg.any()
    # each positive's one-hot target class is the class of the target row it points at
    labels = batch["cls"].view(-1).long()[a.fg_rows]
    assert torch.equal(labels, a.target_scores[a.fg].argmax(-1))
    assert target_rows(torch.tensor([0.0, 1.0, 1.0]), torch.tensor([[0, 0], [1, 0]]), torch.tensor([[True, False], [True, True]])).tolist() == [[0, -1], [2, 1]]


def test_dropped_positives_get_no_gradient_and_are_not_background(model):
    batch = make_batch()
    fam = AnchorFreeLoss(model)
    preds = model(batch["img"])
    d = fam.decode(preds)
    d.pred_scores.retain_grad()
    d.pred_distri.retain_grad()
    a = fam.assign(d, batch)
    fg_idx = a.fg.nonzero()
    assert len(fg_idx) >= 4
    keep = a.fg.clone()
    dropped = fg_idx[::2]  # drop every other positive
    keep[dropped[:, 0], dropped[:, 1]] = False
    loss, _ = fam.masked_loss(d, a, keep)
    loss.sum().backward()
    gs, gd = d.pred_scores.grad, d.pred_distri.grad
    for b, j in dropped.tolist():
        assert torch.all(gs[b, j] == 0), "a dropped positive must not be taught as background"
        assert torch.all(gd[b, j] == 0)
    kept = (a.fg & keep).nonzero().tolist()
    assert all(gd[b, j].abs().sum() > 0 for b, j in kept)
    # a background anchor still learns 'background'
    bg = (~a.fg).nonzero()[0].tolist()
    assert gs[bg[0], bg[1]].abs().sum() > 0


@pytest.mark.parametrize("balance", ["median", "class", "none"])
def test_batch_without_targets_is_finite(model, balance):
    batch = {"img": torch.rand(2, 3, 64, 64), "batch_idx": torch.zeros(0), "cls": torch.zeros(0, 1), "bboxes": torch.zeros(0, 4)}
    pair = CoTeachPair(model, make_model(1), CoTeachConfig(select_balance=balance))
    pair.rate = 0.2
    loss, items = pair(batch)
    assert torch.isfinite(loss).all() and float(items["keep_f"]) == 1.0
    loss.sum().backward()


def test_drop_rule_both_on_a_real_pair_drops_the_intersection_for_both_models():
    f, g = make_model(0), make_model(1)
    batch = make_batch()
    fam_f, fam_g = AnchorFreeLoss(f), AnchorFreeLoss(g)
    d_f, d_g = fam_f.decode(f(batch["img"])), fam_g.decode(g(batch["img"]))
    a_f, a_g = fam_f.assign(d_f, batch), fam_g.assign(d_g, batch)
    on_f, on_g = fam_g.selection_terms(d_g, a_f, batch, "hard"), fam_f.selection_terms(d_f, a_g, batch, "hard")
    crit = CoTeachCriterion(fam_f, fam_g, CoTeachConfig(drop_rule="both"))
    crit.rate = 0.5

    def dropped_objects(keep, a):  # target rows with a positive in this model, none of them kept
        rows = a.fg_rows
        return {int(r) for r in rows.unique() if not keep[a.fg][rows == r].any()}

    peer_f = dropped_objects(crit.keep_masks(on_f, a_f, batch["cls"])[0], a_f)  # the paper: g's verdict for f
    peer_g = dropped_objects(crit.keep_masks(on_g, a_g, batch["cls"])[0], a_g)
    (keep_f, _, _), (keep_g, _, _) = crit.joint_keep_masks(on_f, a_f, on_g, a_g, batch["cls"])
    both_f, both_g = dropped_objects(keep_f, a_f), dropped_objects(keep_g, a_g)
    assert len(peer_f) == len(peer_g) == 2  # 4 objects, each with positives in both models, half dropped
    assert peer_f != peer_g  # the two rankings disagree here, so the rule has something to decide
    assert both_f == both_g == peer_f & peer_g
    kept = keep_f[a_f.fg]  # every positive of a kept object is kept
    assert all(bool(kept[a_f.fg_rows == r].all()) for r in set(range(4)) - both_f)


def test_hard_signal_definitions(model):
    # box = 1 - CIoU and cls = mean_c BCE(logit, one-hot) at each positive: recompute by hand for the first one
    batch = make_batch()
    fam = AnchorFreeLoss(model)
    d = fam.decode(model(batch["img"]))
    a = fam.assign(d, batch)
    t = fam.selection_terms(d, a, batch, "hard")
    b, j = a.fg.nonzero()[0].tolist()
    logit = d.pred_scores[b, j].float().detach()
    onehot = torch.zeros(3)
    onehot[int(batch["cls"].view(-1)[a.rows[b, j]])] = 1
    bce = -(onehot * torch.log(torch.sigmoid(logit)) + (1 - onehot) * torch.log(1 - torch.sigmoid(logit))).mean()
    assert float(t["cls"][0]) == pytest.approx(float(bce), rel=1e-5)
    assert 0 <= float(t["box"][0]) <= 2
    w = fam.selection_terms(d, a, batch, "weighted")
    ts = a.target_scores[b, j]
    assert float(w["box"][0]) == pytest.approx(float(t["box"][0] * ts.sum()), rel=1e-5)


def test_end2end_head_refused():
    with pytest.raises(NotImplementedError, match="end-to-end"):
        AnchorFreeLoss(make_model(0, "yolo26n.yaml"))


def test_objectness_term_refused_for_anchor_free(model):
    fam = AnchorFreeLoss(model)
    with pytest.raises(ValueError, match="obj"):
        CoTeachCriterion(fam, fam, CoTeachConfig(select_loss="box+obj"))


def test_selection_loss_weights():
    terms = {"box": torch.tensor([1.0, 0.5]), "cls": torch.tensor([2.0, 0.0]), "dfl": torch.tensor([9.0, 9.0])}
    # 0.05 * 1.0 + 0.3 * 2.0 = 0.65 ; 0.05 * 0.5 + 0 = 0.025 (dfl not selected)
    assert torch.allclose(candidate_scores(terms, CoTeachConfig().weights)[0], torch.tensor([0.65, 0.025]))
    assert torch.allclose(candidate_scores(terms, CoTeachConfig(select_loss="box").weights)[0], torch.tensor([0.05, 0.025]))


def test_split_keep_masks_box_and_class_terms_apart(model):
    # a positive whose box is dropped but class kept gets class gradient and no box/DFL gradient, and vice versa
    batch = make_batch()
    fam = AnchorFreeLoss(model)
    d = fam.decode(model(batch["img"]))
    d.pred_scores.retain_grad()
    d.pred_distri.retain_grad()
    a = fam.assign(d, batch)
    box_keep = a.fg & (a.rows != 0)  # object 0: box dropped, class kept
    cls_keep = a.fg & (a.rows != 1)  # object 1: class dropped, box kept
    loss, _ = fam.masked_loss(d, a, box_keep, None, cls_keep)
    loss.sum().backward()
    o0, o1 = a.rows == 0, a.rows == 1
    assert o0.any() and o1.any()
    assert torch.count_nonzero(d.pred_distri.grad[o0]) == 0 and torch.count_nonzero(d.pred_scores.grad[o0]) > 0
    assert torch.count_nonzero(d.pred_scores.grad[o1]) == 0 and torch.count_nonzero(d.pred_distri.grad[o1]) > 0
    # both masks equal: the same loss as the joint drop
    joint, _ = fam.masked_loss(d, a, box_keep & cls_keep)
    same, _ = fam.masked_loss(d, a, box_keep & cls_keep, None, box_keep & cls_keep)
    assert torch.allclose(joint, same)


@pytest.mark.parametrize("tau, ignored", [(0.5, True), (0.999, False)])
def test_missed_objects_seen_by_both_models_are_not_background(tau, ignored):
    # both models' class biases at +3 (sigmoid 0.95): they "see" an object at every anchor. With missed_conf 0.5 no
    # background anchor is taught as background; with 0.999 nothing changes.
    f, g = make_model(0), make_model(1)
    for m in (f, g):
        for seq in m.model[-1].cv3:
            seq[-1].bias.data.fill_(3.0)
    batch = make_batch()
    crit = CoTeachCriterion(AnchorFreeLoss(f), AnchorFreeLoss(g), CoTeachConfig(missed_conf=tau, mine_conf=None))
    crit.rate = 0.2
    lf, lg = crit.loss_f, crit.loss_g
    d_f = lf.decode(f(batch["img"]))
    d_f.pred_scores.retain_grad()
    decode = lf.decode
    lf.decode = lambda preds: d_f  # hand the criterion this decoded output, to read its gradient
    loss, _ = crit(None, g(batch["img"]), batch)
    lf.decode = decode
    loss[:3].sum().backward()
    a = lf.assign(d_f, batch)
    bg_grad = d_f.pred_scores.grad[~a.fg]
    assert (torch.count_nonzero(bg_grad) == 0) == ignored
    assert torch.count_nonzero(d_f.pred_scores.grad[a.fg]) > 0  # positives are taught either way
