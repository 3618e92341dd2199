"""Box correction by the peer: pure blending by hand, the two families' frames round-trip, the criterion's gate."""

import pytest
import torch

from yolov5_coteach.compat import bbox_iou
from yolov5_coteach.correction import agreement_weights, corrected_targets, object_boxes


def label_and_shrunk(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's labels as normalised xyxy, and each cut to 80 % of its width (IoU 0.8 with the label)."""
    xywh = batch["bboxes"]
    label = torch.cat([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2], 1)
    shrunk = label.clone()
    shrunk[:, 2] = label[:, 0] + 0.8 * (label[:, 2] - label[:, 0])
    return label, shrunk


def test_blend_and_gates_by_hand():
    t = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]])
    p = torch.tensor([[2.0, 0.0, 12.0, 10.0], [2.0, 0.0, 12.0, 10.0], [30.0, 30.0, 40.0, 40.0]])
    new, moved = corrected_targets(t, p, torch.tensor([1.0, 0.4, 0.9]), strength=0.5)
    assert moved.tolist() == [True, False, False]  # confident and overlapping / not confident / elsewhere
    assert new[0].tolist() == [1.0, 0.0, 11.0, 10.0] and torch.equal(new[1:], t[1:])
    box, conf = object_boxes(torch.tensor([[0.0, 0, 2, 2], [0.0, 0, 4, 4], [1.0, 1, 2, 2]]),
                             torch.tensor([1.0, 1.0, 0.5]), torch.tensor([0, 0, 2]), 3)
    assert box[0].tolist() == [0.0, 0.0, 3.0, 3.0] and conf.tolist() == [1.0, 0.0, 0.5]
    assert abs(float(bbox_iou(t[:1], p[:1], xywh=False)) - 80 / 120) < 1e-6  # the gate's IoU (Ultralytics')


def test_agreement_gate_by_hand():
    t = torch.tensor([[0.0, 0.0, 10.0, 10.0]]).repeat(5, 1)
    own = torch.tensor([[0.0, 0, 8, 10], [0.0, 0, 10, 10], [0.0, 0, 8, 10], [0.0, 0, 9, 10], [0.0, 0, 9, 10]])
    peer = torch.tensor([[0.0, 0, 8, 10], [0.0, 0, 8, 10], [30.0, 30, 40, 40], [0.0, 0, 8, 10], [0.0, 0, 9, 10]])
    w, moved = agreement_weights(t, own, peer, strength=0.8, margin=0.2)
    # row 0: the models agree (IoU 1.0), each at 0.8 with the label: gap 0.2 = margin -> full strength 0.8
    # row 1: the model fits the label (IoU 1.0 > 0.8 between the models): gap < 0, a clean box stays
    # row 2: the peer is elsewhere (IoU 0 with the label): never moved whatever the gap
    # row 3: IoU(own, peer) 8/9 = 0.889 < IoU(own, label) 0.9: gap -0.011, stays
    # row 4: both at 0.9 with the label, 1.0 with each other: gap 0.1 -> half the strength, 0.4
    assert torch.allclose(w, torch.tensor([0.8, 0.0, 0.0, 0.0, 0.4]), atol=1e-4)
    assert moved.tolist() == [True, False, False, False, True]


def test_agree_median_gate_by_hand():
    t = torch.tensor([[0.0, 0.0, 10.0, 10.0]]).repeat(4, 1)
    own = torch.tensor([[0.0, 0, 8, 10], [0.0, 0, 9, 10], [0.0, 0, 9, 10], [0.0, 0, 9.5, 10]])
    peer = torch.tensor([[0.0, 0, 8, 10], [0.0, 0, 9, 10], [0.0, 0, 9, 10], [0.0, 0, 9, 10]])
    # gaps 0.2, 0.1, 0.1 and 9/9.5 - 0.95 = -0.003; the batch median (torch: the lower middle value) is 0.1
    w, _ = agreement_weights(t, own, peer, strength=1.0, margin=0.2)
    assert torch.allclose(w, torch.tensor([1.0, 0.5, 0.5, 0.0]), atol=1e-4)
    w, moved = agreement_weights(t, own, peer, strength=1.0, margin=0.2, center=True)
    assert torch.allclose(w, torch.tensor([0.5, 0.0, 0.0, 0.0]), atol=1e-4)
    assert moved.tolist() == [True, False, False, False]
    # a negative median (models that fit most labels) is not subtracted: the gate is then the plain agree gate
    own2, peer2 = own.clone(), peer.clone()
    own2[1:3], peer2[1:3] = t[1:3], torch.tensor([[0.0, 0, 9, 10]])  # two rows fitted: gap 0.9 - 1.0 = -0.1
    w, _ = agreement_weights(t, own2, peer2, 1.0, 0.2, center=True)
    assert torch.allclose(w, agreement_weights(t, own2, peer2, 1.0, 0.2)[0]) and abs(float(w[0]) - 1.0) < 1e-4


def test_agreement_floor_by_hand():
    t = torch.tensor([[0.0, 0.0, 10.0, 10.0]]).repeat(3, 1)
    b = torch.tensor([[0.0, 0, 8, 10], [0.0, 0, 9.5, 10], [0.0, 0, 7, 10]])  # both models there: gaps 0.2, 0.05, 0.3
    w, moved = agreement_weights(t, b, b.clone(), strength=1.0, margin=0.1, floor=0.1)
    # (gap - floor) / margin: 1.0 at 0.2, nothing under the floor (0.05), capped at the strength beyond 0.2
    assert torch.allclose(w, torch.tensor([1.0, 0.0, 1.0]), atol=1e-4) and moved.tolist() == [True, False, True]
    w, _ = agreement_weights(t, b, b.clone(), strength=0.6, margin=0.2, floor=0.04)
    assert torch.allclose(w, torch.tensor([0.48, 0.03, 0.6]), atol=1e-4)  # 0.6 · (0.16, 0.01, 0.26) / 0.2, capped


def test_anchor_free_targets_round_trip_through_normalised_boxes():
    from tests.test_loss import decoded_and_assigned

    _, fam, batch, d, a = decoded_and_assigned()
    before = a.target_bboxes.clone()
    xywh = batch["bboxes"]
    label = torch.cat([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2], 1)
    fam.set_target_boxes(d, a, label, torch.ones(len(label), dtype=torch.bool))
    assert torch.allclose(a.target_bboxes[a.fg], before[a.fg], atol=1e-4)  # the label itself: nothing changes
    boxes, prob = fam.peer_boxes(d, a, batch)  # the model's own boxes as targets: its box loss there vanishes
    ob = torch.zeros(a.n_targets, 4)
    ob[a.fg_rows] = boxes  # one positive per object is enough for the check below
    fam.set_target_boxes(d, a, ob, torch.ones(a.n_targets, dtype=torch.bool))
    last = {int(r): i for i, r in enumerate(a.fg_rows.tolist())}
    k = torch.tensor(sorted(last.values()))
    assert torch.allclose(a.target_bboxes[a.fg][k], (d.pred_bboxes * d.stride_tensor)[a.fg][k], atol=1e-3)
    assert ((prob > 0) & (prob < 1)).all()


def test_anchor_head_targets_round_trip_in_each_positive_frame():
    from tests.test_anchor import _batch, _model
    from yolov5_coteach.anchor.loss import AnchorLoss

    model = _model(3)
    batch = _batch(3)
    p = model(batch["img"])
    fam = AnchorLoss(model)
    a = fam.assign(p, batch)
    before = [t.clone() for t in a.pos.tbox]
    xywh = batch["bboxes"]
    label = torch.cat([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2], 1)
    fam.set_target_boxes(p, a, label, torch.ones(len(label), dtype=torch.bool))
    for t0, t1 in zip(before, a.pos.tbox):
        assert torch.allclose(t0, t1, atol=1e-4)  # the label in every positive's own frame: unchanged
    # the peer's decoded boxes as the targets of a single-positive check: 1 - IoU(pred, target) = 0 there
    boxes, prob = fam.peer_boxes(p, a, batch)
    j = 0
    row = int(a.fg_rows[j])
    ob = label.clone()
    ob[row] = boxes[j]
    fam.set_target_boxes(p, a, ob, torch.arange(len(label)) == row)
    ps = p[0][a.pos.indices[0][0][:1], a.pos.indices[0][1][:1], a.pos.indices[0][2][:1], a.pos.indices[0][3][:1]]
    iou = fam.pred_iou(ps.float(), a.pos.anchors[0][:1], a.pos.tbox[0][:1])
    assert abs(float(iou) - 1.0) < 1e-3 and ((prob > 0) & (prob < 1)).all()


def test_criterion_moves_boxes_only_where_the_peer_sees_them():
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion
    from yolov5_coteach.loss import AnchorFreeLoss

    f, g = make_model(0), make_model(1)
    batch = make_batch()
    crit = CoTeachCriterion(AnchorFreeLoss(f), AnchorFreeLoss(g), CoTeachConfig(box_correct=1.0, correct_conf=0.99))
    crit.rate = 0.2
    crit(f(batch["img"]), g(batch["img"]), batch)
    assert crit.moved_share == 0.0  # a random peer is never that confident: nothing moves
    # a peer that sees every object 0.02 to the right with confidence 0.9: at rate = r_hat (full ramp) and strength 1
    # each target of f moves 0.9 of the way; g's targets are judged by f (random, not confident): they stay
    crit = CoTeachCriterion(AnchorFreeLoss(f), AnchorFreeLoss(g), CoTeachConfig(box_correct=1.0, noise_rate=0.2))
    crit.rate = 0.2
    xywh = batch["bboxes"]
    label = torch.cat([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2], 1)
    shifted = label + torch.tensor([0.02, 0.0, 0.02, 0.0])

    def g_sees(d, a, b):
        return shifted[a.fg_rows], torch.full((int(a.fg.sum()),), 0.9)

    crit.loss_g.peer_boxes = g_sees  # g judging f's objects
    captured = {}
    orig = crit.loss_f.masked_loss

    def spy(d, a, *rest):
        captured["a"] = a
        return orig(d, a, *rest)

    crit.loss_f.masked_loss = spy
    crit(f(batch["img"]), g(batch["img"]), batch)
    a = captured["a"]
    want = (label + 0.9 * (shifted - label))[a.fg_rows] * 64
    assert torch.allclose(a.target_bboxes[a.fg], want, atol=1e-3)


def test_class_correction_in_both_families():
    from tests.test_anchor import _batch, _model
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.anchor.loss import AnchorLoss
    from yolov5_coteach.correction import corrected_classes
    from yolov5_coteach.loss import AnchorFreeLoss

    # anchor-free: moved objects' positives get alignment x the mixed target, the others keep alignment x one-hot
    model = make_model(0)
    fam = AnchorFreeLoss(model)
    batch = make_batch()
    d = fam.decode(model(batch["img"]))
    a = fam.assign(d, batch)
    align = a.target_scores[a.fg].sum(-1, keepdim=True)
    before = a.target_scores[a.fg].clone()
    mixed = torch.tensor([[0.2, 0.8, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    moved = torch.tensor([True, False, False, False])
    fam.set_class_targets(a, mixed, moved)
    m = (a.fg_rows == 0)[:, None]
    assert torch.allclose(a.target_scores[a.fg], torch.where(m, align * mixed[a.fg_rows], before))
    # anchor head: a.soft per row; objectness targets are untouched by a class correction
    model = _model(3)
    batch = _batch(3)
    p = model(batch["img"])
    fam = AnchorLoss(model)
    a = fam.assign(p, batch)
    plain = fam.masked_loss(p, a)[0]
    labels = batch["cls"].view(-1).long()
    probs = torch.nn.functional.one_hot((labels + 1) % 3, 3).float() * 0.9
    t, mv = corrected_classes(labels, probs, probs, 1.0)
    assert mv.all()
    fam.set_class_targets(a, t, mv)
    out = fam.masked_loss(p, a)[0]
    assert out[0] == plain[0] and torch.allclose(out[1], plain[1]) and out[2] != plain[2]  # only the class term


def test_criterion_corrects_classes_both_models_name():
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion
    from yolov5_coteach.loss import AnchorFreeLoss

    f, g = make_model(0), make_model(1)
    batch = make_batch()
    labels = batch["cls"].view(-1).long()
    onehot = torch.nn.functional.one_hot(labels, 3).float()
    nxt = torch.nn.functional.one_hot((labels + 1) % 3, 3).float()

    def best_only(rows):  # an object's first positive carries the probabilities, the rest 5 % of them (the mean of
        first = torch.ones(len(rows), dtype=torch.bool)  # 3+ positives is under class_conf 0.3: the best is read)
        first[1:] = rows[1:] != rows[:-1]
        return torch.where(first, 1.0, 0.05)

    def run(probs_f, probs_g, strength=1.0):
        cfg = CoTeachConfig(class_correct=strength, noise_rate=0.2, mine_conf=None)
        crit = CoTeachCriterion(AnchorFreeLoss(f), AnchorFreeLoss(g), cfg)
        crit.rate = 0.1  # half the ramp: w = strength * 0.5
        seen = {}
        for side, probs in (("f", probs_f), ("g", probs_g)):
            fam = getattr(crit, f"loss_{side}")
            fam.peer_class_probs = lambda d, a, pr=probs: pr[a.fg_rows] * best_only(a.fg_rows)[:, None]
            orig = fam.masked_loss
            fam.masked_loss = lambda d, a, *r, o=orig, s=side: seen.setdefault(s, a) and o(d, a, *r)
        crit(f(batch["img"]), g(batch["img"]), batch)
        return crit, seen

    def direction(a):  # each positive's class target, divided by its alignment
        ts = a.target_scores[a.fg]
        return ts / ts.sum(-1, keepdim=True)

    crit, seen = run(nxt * 0.6, nxt * 0.6)  # both models name the next class at 0.6 on their best positive
    want = onehot + 0.5 * (nxt - onehot)
    for side in ("f", "g"):
        a = seen[side]
        assert torch.allclose(direction(a), want[a.fg_rows], atol=1e-5), side
    moved = sum(len(torch.unique(seen[s].fg_rows)) for s in ("f", "g"))
    assert crit.class_corrected == moved > 0
    # f names the labelled class: the models disagree and no target moves
    crit, seen = run(onehot * 0.6, nxt * 0.6)
    a = seen["f"]
    assert torch.allclose(direction(a), onehot[a.fg_rows], atol=1e-5) and crit.class_corrected == 0
    # under class_conf (0.3) on either model: nothing moves
    crit, seen = run(nxt * 0.25, nxt * 0.6)
    assert crit.class_corrected == 0


def test_criterion_agree_gate_moves_only_boxes_both_models_place_elsewhere():
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion
    from yolov5_coteach.loss import AnchorFreeLoss

    f, g = make_model(0), make_model(1)
    batch = make_batch()
    label, shrunk = label_and_shrunk(batch)
    cfg = CoTeachConfig(box_correct=1.0, correct_gate="agree", agree_margin=0.2, noise_rate=0.2)
    for own_f, want_w in ((shrunk, 1.0), (label, 0.0)):  # f agrees with g off the label / f fits the label
        crit = CoTeachCriterion(AnchorFreeLoss(f), AnchorFreeLoss(g), cfg)
        crit.rate = 0.2  # full ramp
        crit.loss_f.peer_boxes = lambda d, a, b, o=own_f: (o[a.fg_rows], torch.full((int(a.fg.sum()),), 0.3))
        crit.loss_g.peer_boxes = lambda d, a, b: (shrunk[a.fg_rows], torch.full((int(a.fg.sum()),), 0.3))
        captured = {}
        for side in ("f", "g"):
            fam = getattr(crit, f"loss_{side}")
            orig = fam.masked_loss
            fam.masked_loss = lambda d, a, *r, o=orig, s=side: captured.setdefault(s, a) and o(d, a, *r)
        crit(f(batch["img"]), g(batch["img"]), batch)
        for side, peer in (("f", shrunk), ("g", own_f)):  # each model's target moves toward its peer's box
            a = captured[side]
            want = (label + want_w * (peer - label))[a.fg_rows] * 64
            assert torch.allclose(a.target_bboxes[a.fg], want, atol=1e-3), (side, want_w)
        assert crit.moved_share == (1.0 if want_w else 0.0)


def test_agree_gate_on_the_anchor_head():
    from tests.test_anchor import _batch, _model
    from yolov5_coteach.anchor.loss import AnchorLoss
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion

    f, g = _model(3), _model(3)
    batch = _batch(3)
    label, shrunk = label_and_shrunk(batch)
    cfg = CoTeachConfig(box_correct=1.0, correct_gate="agree", noise_rate=0.2)
    out = {}
    for own_f in ("off", "fit"):
        crit = CoTeachCriterion(AnchorLoss(f), AnchorLoss(g), cfg)
        crit.rate = 0.2
        for fam, boxes in ((crit.loss_f, shrunk if own_f == "off" else label), (crit.loss_g, shrunk)):
            def seen(p, a, b, bx=boxes):
                return bx[a.fg_rows], torch.full((len(a.fg_rows),), 0.3)
            fam.peer_boxes = seen
        crit(f(batch["img"]), g(batch["img"]), batch)
        out[own_f] = crit.moved_share
    # the rejected sliver and the empty image have no positives; every object with positives moves when both models
    # place it at 80 % of its width, none when f fits the label (g's last side is judged by f there)
    assert abs(out["off"] - 0.8) < 1e-6 and out["fit"] == 0.0  # 4 of 5 objects


def test_frozen_gate_moves_toward_the_judges_never_the_live_models():
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion
    from yolov5_coteach.loss import AnchorFreeLoss

    f, g = make_model(0), make_model(1)
    batch = make_batch()
    label, shrunk = label_and_shrunk(batch)
    boxes = {"shrunk": shrunk, "label": label}

    def run(judges, floor=0.0):
        cfg = CoTeachConfig(box_correct=1.0, correct_gate="agree-frozen", agree_margin=0.2, agree_floor=floor,
                            noise_rate=0.2)
        crit = CoTeachCriterion(AnchorFreeLoss(f), AnchorFreeLoss(g), cfg)
        crit.rate = 0.2
        captured = {}
        for side in ("f", "g"):
            fam = getattr(crit, f"loss_{side}")
            dec, orig = fam.decode, fam.masked_loss
            fam.decode = lambda p, o=dec: p if isinstance(p, str) else o(p)  # a judge's "output" names its boxes
            # the live models place every object at the shrunk box: the frozen gate must not listen to them
            fam.peer_boxes = lambda d, a, b: ((boxes[d] if isinstance(d, str) else shrunk)[a.fg_rows],
                                              torch.full((len(a.fg_rows),), 0.3))
            fam.masked_loss = lambda d, a, *r, o=orig, s=side: captured.setdefault(s, a) and o(d, a, *r)
        crit(f(batch["img"]), g(batch["img"]), batch, judge_preds=judges)
        return crit, captured

    for judges, floor, want_w in ((None, 0.0, 0.0),  # no judges yet: nothing moves, however the live models agree
                                  (("shrunk", "shrunk"), 0.0, 1.0),  # both judges off the label alike: gap 0.2
                                  (("shrunk", "shrunk"), 0.1, 0.5),  # the floor takes 0.1 of that gap
                                  (("shrunk", "label"), 0.0, 0.0)):  # one judge fits the label: gap -0.2
        crit, captured = run(judges, floor)
        for side in ("f", "g"):  # both models get the same target, toward the judges' mean box
            a = captured[side]
            want = (label + want_w * (shrunk - label))[a.fg_rows] * 64
            assert torch.allclose(a.target_bboxes[a.fg], want, atol=1e-3), (judges, floor, side)
        assert crit.moved_share == (1.0 if want_w else 0.0)


def test_pair_runs_the_judges_only_when_they_can_move_a_box_or_rank_one():
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.pair import CoTeachPair

    f, g = make_model(0), make_model(1)
    pair = CoTeachPair(f, g, {"box_correct": 1.0, "correct_gate": "agree-frozen"})
    batch = make_batch()
    seen = []
    pair.loss(batch)  # builds the criterion
    pair.criterion.__class__ = type("Spy", (pair.criterion.__class__,), {
        "__call__": lambda self, pf, pg, b, judge_preds=None: seen.append(judge_preds) or (torch.zeros(6), {})})
    pair.rate = 0.2
    pair.loss(batch)  # no judges taken yet
    pair.freeze_judges(make_model(2), make_model(3))
    pair.rate = 0.0
    pair.loss(batch)  # the forget rate (and so the correction's ramp) is 0
    pair.rate = 0.2
    pair.loss(batch)
    assert seen[:2] == [None, None] and len(seen[2]) == 2
    assert all(not j.training and not any(p.requires_grad for p in j.parameters()) for j in pair.judges)
    assert not any(k.startswith("judges") for k in pair.state_dict())  # not submodules: no optimizer, EMA or DDP
    want = pair.judges[0](batch["img"])
    assert torch.allclose(seen[2][0][1]["scores"], want[1]["scores"])  # f's judge, in eval mode
    for coteach, runs in (({"select_judges": "max"}, True), ({"box_correct": 1.0}, False)):  # conf gate: no judges
        pair = CoTeachPair(make_model(0), make_model(1), coteach)
        pair.loss(batch)
        seen.clear()
        pair.criterion.__class__ = type("Spy", (pair.criterion.__class__,), {
            "__call__": lambda self, pf, pg, b, judge_preds=None: seen.append(judge_preds) or (torch.zeros(6), {})})
        pair.freeze_judges(make_model(2), make_model(3))
        pair.rate = 0.2
        pair.loss(batch)
        assert (seen[0] is not None) == runs, coteach


def test_dropped_objects_and_relabel_by_hand():
    from yolov5_coteach.correction import dropped_objects, relabel_dropped

    # object 0: one of two positives kept; 1: both dropped; 2: no positive (never "dropped"); 3: its one positive dropped
    keep = torch.tensor([True, False, False, False, False])
    rows = torch.tensor([0, 0, 1, 1, 3])
    assert dropped_objects(keep, rows, 4).tolist() == [False, True, False, True]
    labels = torch.tensor([0, 1, 2, 2])
    dropped = torch.tensor([True, True, True, True])
    own = torch.tensor([[0.9, 0.0, 0.0], [0.6, 0.3, 0.0], [0.0, 0.7, 0.1], [0.0, 0.55, 0.1]])
    peer = torch.tensor([[0.8, 0.0, 0.0], [0.1, 0.2, 0.5], [0.1, 0.5, 0.2], [0.0, 0.45, 0.1]])
    new, moved = relabel_dropped(labels, dropped, own, peer, min_conf=0.5)
    # 0: both agree on its own label (nothing to change); 1: the models name different classes; 2: both name class 1,
    # 0.7 and 0.5 >= 0.5; 3: both name class 1 but the peer only at 0.45
    assert moved.tolist() == [False, False, True, False] and new.tolist() == [0, 1, 1, 2]
    new, moved = relabel_dropped(labels, torch.tensor([True, True, False, True]), own, peer, min_conf=0.5)
    assert not moved.any() and new.tolist() == labels.tolist()  # a kept object is never relabelled


@pytest.mark.parametrize("family", ["anchor-free", "anchor"])
def test_criterion_keeps_dropped_boxes_both_models_name_as_another_class(family):
    from tests.test_anchor import _batch, _model
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.anchor.loss import AnchorLoss
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion
    from yolov5_coteach.loss import AnchorFreeLoss

    if family == "anchor":
        f, g, batch, Fam = _model(3), _model(3), _batch(3), AnchorLoss
    else:
        f, g, batch, Fam = make_model(0), make_model(1), make_batch(), AnchorFreeLoss
    labels = batch["cls"].view(-1).long()
    other = torch.nn.functional.one_hot((labels + 1) % 3, 3).float() * 0.9  # both sure of the next class

    def first_positive(rows):  # the first positive of each run of an object's positives carries the probabilities,
        first = torch.ones(len(rows), dtype=torch.bool)  # the rest 5 % of them: the best positive is read, not the mean
        first[1:] = rows[1:] != rows[:-1]
        return torch.where(first | (torch.bincount(rows)[rows] == 1), 1.0, 0.05)

    def run(relabel_conf, own_probs):
        cfg = CoTeachConfig(noise_rate=0.5, mine_conf=None, select_balance="none", relabel_conf=relabel_conf,
                            class_correct=0.0)
        crit = CoTeachCriterion(Fam(f), Fam(g), cfg)
        crit.rate = 0.5  # half of the objects with positives are dropped for each model
        seen = {}
        for side, probs in (("f", own_probs), ("g", other)):
            fam = getattr(crit, f"loss_{side}")
            fam.peer_class_probs = lambda d, a, pr=probs: pr[a.fg_rows] * first_positive(a.fg_rows)[:, None]
            orig = fam.masked_loss
            fam.masked_loss = lambda d, a, keep, *r, o=orig, s=side: seen.setdefault(s, (a, keep)) and o(d, a, keep, *r)
        crit(f(batch["img"]), g(batch["img"]), batch)
        return crit, seen

    crit, seen = run(None, other)
    a, keep = seen["f"]
    assert not keep[a.fg].all() and crit.relabelled == 0  # off: dropped boxes are ignored
    dropped = torch.zeros(a.n_targets, dtype=torch.bool)
    dropped[a.fg_rows[~keep[a.fg]]] = True
    crit, seen = run(0.5, other)
    for side in ("f", "g"):
        a, keep = seen[side]
        assert keep[a.fg].all()  # every dropped object is back, as the class both models name
    a, _ = seen["f"]
    if family == "anchor":
        want = torch.where(dropped[:, None], other / 0.9, torch.nn.functional.one_hot(labels, 3).float())
        assert torch.equal(a.soft[torch.unique(a.fg_rows)], want[torch.unique(a.fg_rows)])
    else:
        ts = a.target_scores[a.fg]
        cls = ts.argmax(-1)
        assert torch.equal(cls, torch.where(dropped[a.fg_rows], (labels[a.fg_rows] + 1) % 3, labels[a.fg_rows]))
    assert crit.relabelled >= int(dropped.sum())  # f's relabelled objects, plus g's
    # f itself names the labelled class: the two models disagree, so nothing is relabelled and the drops stand
    crit, seen = run(0.5, torch.nn.functional.one_hot(labels, 3).float() * 0.9)
    a, keep = seen["f"]
    assert not keep[a.fg].all() and crit.relabelled == 0


@pytest.mark.parametrize("family", ["anchor-free", "anchor"])
def test_relabel_and_class_correction_read_the_class_probabilities_once(family):
    """With ``relabel_conf`` and ``class_correct`` both on, each model's class probabilities on each side's positives
    are read once per mini-batch (shared by the two steps), and the result is the same as reading them twice."""
    from tests.test_anchor import _batch, _model
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.anchor.loss import AnchorLoss
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion
    from yolov5_coteach.loss import AnchorFreeLoss

    if family == "anchor":
        f, g, batch, Fam = _model(3), _model(3), _batch(3), AnchorLoss
    else:
        f, g, batch, Fam = make_model(0), make_model(1), make_batch(), AnchorFreeLoss
    preds_f, preds_g = f(batch["img"]), g(batch["img"])
    labels = batch["cls"].view(-1).long()
    other = torch.nn.functional.one_hot((labels + 1) % 3, 3).float() * 0.9  # both sure of the next class

    def run(share: bool):
        cfg = CoTeachConfig(noise_rate=0.5, mine_conf=None, select_balance="none", relabel_conf=0.5, class_correct=1.0)
        crit = CoTeachCriterion(Fam(f), Fam(g), cfg)
        crit.rate = 0.5
        calls = []
        for side in ("f", "g"):
            fam = getattr(crit, f"loss_{side}")
            fam.peer_class_probs = lambda d, a, s=side: calls.append(s) or other[a.fg_rows]
        if not share:  # the reference: every step reads its own
            plain = crit._class_maxes
            crit._class_maxes = lambda side, cache: plain(side, None)
        loss, _ = crit(preds_f, preds_g, batch)
        return loss, calls, crit

    loss, calls, crit = run(True)
    ref, ref_calls, ref_crit = run(False)
    assert sorted(calls) == ["f", "f", "g", "g"] and len(ref_calls) == 8  # own + peer, per side; twice as many before
    assert crit.relabelled == ref_crit.relabelled and crit.class_corrected == ref_crit.class_corrected
    assert crit.class_corrected > 0 and crit.relabelled > 0
    assert torch.equal(loss, ref)


def _pair_on_a_batch(family: str):
    """Two models of one head, a batch, its labels (xyxy) and each label cut to 80 % of its width (IoU 0.8)."""
    from tests.test_anchor import _batch, _model
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.anchor.loss import AnchorLoss
    from yolov5_coteach.loss import AnchorFreeLoss

    if family == "anchor":
        f, g, batch, Fam = _model(3), _model(3), _batch(3), AnchorLoss
    else:
        f, g, batch, Fam = make_model(0), make_model(1), make_batch(), AnchorFreeLoss
    return (f, g, batch, Fam, *label_and_shrunk(batch))


def _dropping_criterion(Fam, f, g, **keys):
    """A pair's criterion that drops half of the objects with positives for each model (raw ranking, no mining, no
    class correction), with the dropped-box rescue under test in ``keys``."""
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion

    cfg = CoTeachConfig(noise_rate=0.5, mine_conf=None, select_balance="none", class_correct=0.0, **keys)
    crit = CoTeachCriterion(Fam(f), Fam(g), cfg)
    crit.rate = 0.5
    return crit


def _first_positives(a) -> torch.Tensor:
    """(M,) bool, the positives that start a run of one object's positives (every object's first among them)."""
    first = torch.ones(len(a.fg_rows), dtype=torch.bool)
    first[1:] = a.fg_rows[1:] != a.fg_rows[:-1]
    return first


def test_best_positive_boxes_and_rebox_by_hand():
    from yolov5_coteach.correction import best_positive_boxes, rebox_dropped

    boxes = torch.tensor([[0.0, 0, 4, 4], [1.0, 1, 9, 9], [0.0, 0, 2, 2], [5.0, 5, 6, 6]])
    box, conf = best_positive_boxes(boxes, torch.tensor([0.3, 0.8, 0.8, 0.1]), torch.tensor([0, 0, 2, 2]), 3)
    # object 0: its second positive is the best (0.8); object 1: no positive; object 2: its first (0.8 > 0.1)
    assert box.tolist() == [[1.0, 1, 9, 9], [0.0, 0, 0, 0], [0.0, 0, 2, 2]] and conf.tolist() == pytest.approx(
        [0.8, 0.0, 0.8])
    t = torch.tensor([[0.0, 0.0, 10.0, 10.0]]).repeat(6, 1)
    own = torch.tensor([[1.0, 1, 9, 9], [1.0, 1, 9, 9], [1.0, 1, 9, 9], [1.0, 1, 9, 9], [0.0, 0, 5, 5], [1.0, 1, 9, 9]])
    peer = torch.tensor([[1.0, 1, 9, 9], [1.0, 1, 9, 9], [1.0, 1, 9, 9], [1.0, 1, 9, 7], [0.0, 0, 5, 5], [1.0, 1, 9, 9]])
    c_own = torch.tensor([0.9, 0.9, 0.4, 0.9, 0.9, 0.9])
    c_peer = torch.tensor([0.6, 0.9, 0.9, 0.9, 0.9, 0.9])
    dropped = torch.tensor([True, False, True, True, True, True])
    new, moved = rebox_dropped(t, dropped, own, c_own, peer, c_peer, min_conf=0.5)
    # 0: dropped, both detect its class (0.9 / 0.6), same box (IoU 1), IoU 0.64 with the label: moved
    # 1: kept, never moved; 2: the model itself only at 0.4; 3: IoU(own, peer) 48 / 64 = 0.75 >= 0.7: moved to the mean
    # 4: both on the label's corner, IoU 0.25 with it < 0.4: another object; 5: moved
    assert moved.tolist() == [True, False, False, True, False, True]
    assert new[0].tolist() == [1.0, 1, 9, 9] and new[3].tolist() == [1.0, 1, 9, 8] and torch.equal(new[1], t[1])
    peer[5] = torch.tensor([1.0, 1, 9, 6])  # IoU 40 / 64 = 0.625 < 0.7: the two disagree on the extent
    assert not rebox_dropped(t, dropped, own, c_own, peer, c_peer, min_conf=0.5)[1][5]


@pytest.mark.parametrize("family", ["anchor-free", "anchor"])
def test_criterion_keeps_dropped_boxes_on_the_box_both_models_detect(family):
    f, g, batch, Fam, label, shrunk = _pair_on_a_batch(family)

    def run(rebox_conf, prob):
        crit = _dropping_criterion(Fam, f, g, rebox_conf=rebox_conf)
        seen, moves = {}, {}
        for side in ("f", "g"):
            fam = getattr(crit, f"loss_{side}")

            def detected(d, a, b):  # each object's first positive is its detection; the others weak and elsewhere
                first = _first_positives(a)
                return (torch.where(first[:, None], shrunk[a.fg_rows], label[a.fg_rows] + 0.3),
                        torch.where(first, prob, 0.05))

            fam.peer_boxes = detected
            orig_set, orig_loss = fam.set_target_boxes, fam.masked_loss
            fam.set_target_boxes = lambda d, a, boxes, moved, o=orig_set, s=side: (
                moves.setdefault(s, (boxes.clone(), moved.clone())) and o(d, a, boxes, moved))
            fam.masked_loss = lambda d, a, keep, *r, o=orig_loss, s=side: (
                seen.setdefault(s, (a, keep)) and o(d, a, keep, *r))
        crit(f(batch["img"]), g(batch["img"]), batch)
        return crit, seen, moves

    crit, seen, moves = run(None, 0.9)
    a, keep = seen["f"]
    assert not keep[a.fg].all() and crit.reboxed == 0 and not moves  # off: dropped boxes are ignored
    dropped = torch.zeros(a.n_targets, dtype=torch.bool)
    dropped[a.fg_rows[~keep[a.fg]]] = True
    crit, seen, moves = run(0.5, 0.9)
    for side in ("f", "g"):
        a, keep = seen[side]
        assert keep[a.fg].all()  # every dropped object is back ...
    boxes, moved = moves["f"]
    assert torch.equal(moved, dropped)  # ... and exactly those were moved, to the two models' (equal) detection
    assert torch.allclose(boxes[moved], shrunk[moved]) and torch.equal(boxes[~moved], label[~moved].float())
    if family == "anchor-free":
        a, _ = seen["f"]
        m = moved[a.fg_rows]
        assert torch.allclose(a.target_bboxes[a.fg][m], shrunk[a.fg_rows][m] * 64, atol=1e-3)
    assert crit.reboxed >= int(dropped.sum())  # f's, plus g's
    crit, seen, moves = run(0.5, 0.3)  # neither model is sure of the labelled class: the drops stand
    a, keep = seen["f"]
    assert not keep[a.fg].all() and crit.reboxed == 0 and not moves


def test_confirmed_extents_by_hand():
    from yolov5_coteach.correction import confirmed_extents

    t = torch.tensor([[0.0, 0.0, 10.0, 10.0]]).repeat(6, 1)
    own = torch.tensor([[0.0, 0, 10, 8]] * 6)  # IoU 0.8 with the label
    peer = own.clone()
    peer[3] = torch.tensor([0.0, 0, 10, 6])  # IoU 0.6: the peer's detection does not cover the label tightly
    c_own = torch.tensor([0.9, 0.9, 0.4, 0.9, 0.9, 0.5])
    c_peer = torch.tensor([0.6, 0.9, 0.9, 0.9, 0.9, 0.5])
    dropped = torch.tensor([True, False, True, True, True, True])
    own[4] = torch.tensor([20.0, 20, 30, 30])  # the model itself detects something elsewhere
    # 0: dropped, both confident (0.9 / 0.6) and both at IoU 0.8: confirmed; 1: kept, nothing to confirm;
    # 2: the model itself only at 0.4; 3: the peer at IoU 0.6; 4: the model's detection elsewhere; 5: 0.5 is enough
    ok = confirmed_extents(t, dropped, own, c_own, peer, c_peer, min_conf=0.5, min_iou=0.7)
    assert ok.tolist() == [True, False, False, False, False, True]
    assert confirmed_extents(t, dropped, own, c_own, peer, c_peer, min_conf=0.5, min_iou=0.85).sum() == 0


def _detecting_on_first_positives(fam, side: str, label, shrunk, conf: float, seen: dict) -> None:
    """Patch ``fam`` (one side of a criterion): each object's first positive is its detection (box ``shrunk``,
    confidence ``conf``), the others weak and elsewhere; ``masked_loss`` records ``(a, keep, keep_cls)`` in ``seen``."""
    fam.peer_boxes = lambda d, a, b: (
        torch.where(_first_positives(a)[:, None], shrunk[a.fg_rows], label[a.fg_rows] + 0.3),
        torch.full((len(a.fg_rows),), 0.05))
    fam.peer_confidence = lambda d, a: torch.where(_first_positives(a), conf, 0.05)
    orig_loss = fam.masked_loss
    fam.masked_loss = lambda d, a, keep, ignore=None, keep_cls=None, o=orig_loss, s=side: (
        seen.setdefault(s, (a, keep, keep_cls)) and o(d, a, keep, ignore, keep_cls))


@pytest.mark.parametrize("family", ["anchor-free", "anchor"])
def test_criterion_keeps_the_box_terms_of_dropped_boxes_both_models_detect(family):
    f, g, batch, Fam, label, shrunk = _pair_on_a_batch(family)

    def run(extent_iou, conf):
        crit = _dropping_criterion(Fam, f, g, extent_iou=extent_iou, extent_class="any")
        seen = {}
        for side in ("f", "g"):
            _detecting_on_first_positives(getattr(crit, f"loss_{side}"), side, label, shrunk, conf, seen)
        loss, _ = crit(f(batch["img"]), g(batch["img"]), batch)
        return crit, seen, loss

    from yolov5_coteach.correction import dropped_objects

    crit, seen_off, off = run(None, 0.9)
    a, keep, keep_cls = seen_off["f"]
    assert not keep[a.fg].all() and keep_cls is None and crit.extents_kept == 0  # off: dropped boxes are ignored
    n_dropped = sum(int(dropped_objects(k[a.fg], a.fg_rows, a.n_targets).sum()) for a, k, _ in seen_off.values())
    crit, seen, on = run(0.7, 0.9)
    for side in ("f", "g"):
        a, box, cls = seen[side]
        assert box[a.fg].all()  # every dropped object's box terms are back ...
        assert torch.equal(cls[a.fg], seen_off[side][1][a.fg])  # ... its class terms: exactly the selection's verdict
    assert crit.extents_kept == n_dropped  # f's and g's, each counted once
    # (box, cls, dfl) per model, or (box, obj, cls) on the anchor head: only the box terms change
    box_terms, class_terms = ([0, 2], [1]) if family == "anchor-free" else ([0], [1, 2])
    for i in range(2):
        assert not torch.allclose(on[[3 * i + j for j in box_terms]], off[[3 * i + j for j in box_terms]])
        assert torch.allclose(on[[3 * i + j for j in class_terms]], off[[3 * i + j for j in class_terms]])
    for extent_iou, conf in ((0.7, 0.3), (0.85, 0.9)):  # not confident enough / the detections not tight enough
        crit, seen, loss = run(extent_iou, conf)
        a, keep_again, keep_cls = seen["f"]
        assert keep_cls is None and torch.equal(keep_again, keep) and crit.extents_kept == 0
        assert torch.equal(loss, off)


@pytest.mark.parametrize("family", ["anchor-free", "anchor"])
def test_extent_class_other_keeps_only_the_boxes_both_models_name_as_another_class(family):
    """``extent_class: other``: of the dropped boxes whose extent both models confirm, only those both name as one
    class other than the label keep their box terms; one that either names as labelled, or that the two name
    differently, stays dropped whole."""
    f, g, batch, Fam, label, shrunk = _pair_on_a_batch(family)
    labels = batch["cls"].view(-1).long()
    nc = 3
    n = len(labels)
    other = torch.arange(n) % 2 == 0  # even objects: both models name (label + 1) % nc; odd ones: the label

    def run(extent_class, g_disagrees=False):
        crit = _dropping_criterion(Fam, f, g, extent_iou=0.7, extent_class=extent_class)
        seen = {}
        for side in ("f", "g"):
            fam = getattr(crit, f"loss_{side}")
            _detecting_on_first_positives(fam, side, label, shrunk, 0.9, seen)
            shift = 2 if (side == "g" and g_disagrees) else 1  # g names (label + 2) % nc: the two disagree

            def probs(d, a, shift=shift):
                named = torch.where(other, (labels + shift) % nc, labels)[a.fg_rows]
                return torch.nn.functional.one_hot(named, nc).float() * 0.9 + 0.01
            fam.peer_class_probs = probs
        crit(f(batch["img"]), g(batch["img"]), batch)
        return crit, seen

    from yolov5_coteach.correction import dropped_objects

    crit_any, seen_any = run("any")
    crit, seen = run("other")
    expected_kept = 0
    for side in ("f", "g"):
        a, box_any, verdict = seen_any[side]
        _, box, cls = seen[side]
        assert box_any[a.fg].all()  # "any": every dropped box (all confirmed here) keeps its box terms
        dropped = dropped_objects(verdict[a.fg], a.fg_rows, a.n_targets)
        assert (dropped & other).any() and (dropped & ~other).any()  # the test drops both kinds
        assert torch.equal(box[a.fg], verdict[a.fg] | (dropped & other)[a.fg_rows])  # only the "other" ones are back
        assert torch.equal(cls[a.fg], verdict[a.fg])  # class terms: the selection's verdict
        expected_kept += int((dropped & other).sum())
    assert crit.extents_kept == expected_kept < crit_any.extents_kept
    crit, seen = run("other", g_disagrees=True)  # another class each, but not the same one: nothing is confirmed
    a, keep, keep_cls = seen["f"]
    assert keep_cls is None and crit.extents_kept == 0 and torch.equal(keep[a.fg], seen_any["f"][2][a.fg])


@pytest.mark.parametrize("family", ["anchor-free", "anchor"])
def test_extent_memory_keeps_a_box_only_once_most_readings_named_another_class(family):
    """``extent_memory``: the pair naming another class in one mini-batch is not enough; a box keeps its box terms
    only once that naming held in at least half of its readings so far (the same batch, read again)."""
    f, g, batch, Fam, label, shrunk = _pair_on_a_batch(family)
    labels = batch["cls"].view(-1).long()
    n, nc = len(labels), 3
    other = torch.arange(n) % 2 == 0  # in the readings that name another class: the even objects, as label + 1
    batch = {**batch, "box_id": torch.arange(n) + 10}
    crit = _dropping_criterion(Fam, f, g, extent_iou=0.7, extent_class="other", extent_memory=1.0)
    naming = {"other": False}
    seen = {}
    for side in ("f", "g"):
        fam = getattr(crit, f"loss_{side}")
        _detecting_on_first_positives(fam, side, label, shrunk, 0.9, seen)

        def probs(d, a):
            named = torch.where(other & naming["other"], (labels + 1) % nc, labels)[a.fg_rows]
            return torch.nn.functional.one_hot(named, nc).float() * 0.9 + 0.01
        fam.peer_class_probs = probs

    from yolov5_coteach.correction import dropped_objects

    def step(name_other: bool):
        naming["other"] = name_other
        seen.clear()
        crit.extents_kept = 0
        crit(f(batch["img"]), g(batch["img"]), batch)
        return crit.extents_kept

    assert step(False) == 0 and step(False) == 0  # two readings as labelled
    assert step(True) == 0  # then one naming another class: 1 of 3 readings, so the drops stand
    assert set(crit.extent_memory) == {"f", "g"}
    assert step(True) > 0  # 2 of 4: from now on the "other" boxes keep their box terms ...
    for side in ("f", "g"):
        a, box, cls = seen[side]
        dropped = dropped_objects(cls[a.fg], a.fg_rows, a.n_targets)
        assert (dropped & other).any()
        assert torch.equal(box[a.fg], cls[a.fg] | (dropped & other)[a.fg_rows])  # ... exactly those
        mem = crit.extent_memory[side]
        read = torch.zeros(n, dtype=torch.bool)
        read[a.fg_rows] = True
        assert mem.count[10:10 + n].tolist() == [4 if r else 0 for r in read.tolist()]  # one reading per batch
        assert torch.allclose(mem.mean[10:10 + n][read & other], torch.tensor(0.5))
        assert not mem.mean[10:10 + n][~other].any()
    crit_now = _dropping_criterion(Fam, f, g, extent_iou=0.7, extent_class="other")  # without it: the first such
    for side in ("f", "g"):  # mini-batch is enough
        fam = getattr(crit_now, f"loss_{side}")
        _detecting_on_first_positives(fam, side, label, shrunk, 0.9, {})
        fam.peer_class_probs = getattr(crit, f"loss_{side}").peer_class_probs
    naming["other"] = True
    crit_now(f(batch["img"]), g(batch["img"]), batch)
    assert crit_now.extents_kept > 0 and crit_now.extent_memory is None


def test_best_positive_boxes_without_positives():
    from yolov5_coteach.correction import best_positive_boxes

    box, conf = best_positive_boxes(torch.zeros(0, 4), torch.zeros(0), torch.zeros(0, dtype=torch.long), 2)
    assert box.shape == (2, 4) and not box.any() and conf.tolist() == [0.0, 0.0]
