"""Missed objects as a positive-unlabelled problem (missing.py): the pure rule by hand (layer 1), then both loss
families on a tiny model (layer 2)."""

import pytest
import torch
import torch.nn.functional as F

from yolov5_coteach.config import CoTeachConfig
from yolov5_coteach.missing import unbiased_targets


def test_targets_by_hand():
    t = torch.tensor([0.0, 0.14, 0.35, 0.7, 1.0])
    assert torch.allclose(unbiased_targets(t, 0.3), torch.tensor([0.0, 0.2, 0.5, 1.0, 1.0]))  # /0.7, capped at 1
    assert unbiased_targets(t, 0.0) is t  # off: the tensor itself


def test_the_target_change_is_the_unbiased_risk():
    # a labelled positive's share of the PU risk: (1 + k)·BCE(z, t) for itself and the missed ones like it, minus
    # k·BCE(z, 0) for the missed ones' share of the background term, k = m / (1 - m); one BCE with target t / (1 - m)
    m, k = 0.3, 0.3 / 0.7
    z = torch.linspace(-4, 4, 9)
    for t in (0.2, 0.5, 0.7):
        tt = torch.full_like(z, t)
        pu = (1 + k) * F.binary_cross_entropy_with_logits(z, tt, reduction="none") \
            - k * F.binary_cross_entropy_with_logits(z, torch.zeros_like(z), reduction="none")
        ours = F.binary_cross_entropy_with_logits(z, unbiased_targets(tt, m), reduction="none")
        assert torch.allclose(pu, ours, atol=1e-6)


def test_the_score_a_missed_class_is_pulled_to():
    # one kind of region, labelled "object, target 0.6" 70 % of the time and background (missed) 30 % of the time:
    # the expected BCE gradient (1 - m)(p - t') + m·p is zero at p = (1 - m)·t' : 0.42 as given, 0.6 corrected
    m, t = 0.3, torch.tensor(0.6)

    def grad_at(p, target):
        z = torch.logit(torch.tensor(p)).requires_grad_(True)
        loss = (1 - m) * F.binary_cross_entropy_with_logits(z, target) \
            + m * F.binary_cross_entropy_with_logits(z, torch.tensor(0.0))
        loss.backward()
        return float(z.grad)

    assert grad_at(0.42, t) == pytest.approx(0.0, abs=1e-6)
    assert grad_at(0.6, unbiased_targets(t, m)) == pytest.approx(0.0, abs=1e-6)
    assert grad_at(0.6, t) > 0.01  # as given, a right score 0.6 is pushed down


def test_config_key_its_default_per_mode_and_its_limits():
    from yolov5_coteach.config import PAIR_MISS_RATE

    # unset: a per-object pair's prior (session 59), nothing believed missed in the other modes (the paper's)
    assert PAIR_MISS_RATE == 0.15 and CoTeachConfig().miss_rate == 0.15
    for mode in ("none", "soft", "per-image"):
        assert CoTeachConfig(coteach_mode=mode).miss_rate == 0.0
    assert CoTeachConfig(miss_rate=0.3).miss_rate == 0.3 and CoTeachConfig(miss_rate=0).miss_rate == 0.0
    assert CoTeachConfig(coteach_mode="none", miss_rate=0.3).miss_rate == 0.3
    # the filled-in value is not "given": switching the mode of a default config resolves it for the new mode
    assert "miss_rate" not in CoTeachConfig().given() and CoTeachConfig(miss_rate=0.15).given()["miss_rate"] == 0.15
    assert CoTeachConfig(**{**CoTeachConfig().given(), "coteach_mode": "none"}).miss_rate == 0.0
    for bad in (-0.1, 0.95, True, "0.3"):
        with pytest.raises(ValueError, match="miss_rate"):
            CoTeachConfig(miss_rate=bad)


def test_cli_flag(tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import split_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    assert CoTeachConfig(**split_overrides(resolve_overrides(parse(["--data", str(d)])))[1]).miss_rate == 0.15
    plain = resolve_overrides(parse(["--data", str(d), "--mode", "none"]))
    assert CoTeachConfig(**split_overrides(plain)[1]).miss_rate == 0.0
    off = resolve_overrides(parse(["--data", str(d), "--miss-rate", "0"]))
    assert CoTeachConfig(**split_overrides(off)[1]).miss_rate == 0.0
    ov = resolve_overrides(parse(["--data", str(d), "--miss-rate", "0.25"]))
    assert CoTeachConfig(**split_overrides(ov)[1]).miss_rate == 0.25


def test_anchor_free_head_moves_only_the_positives_class_targets():
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.criterion import CoTeachCriterion
    from yolov5_coteach.loss import AnchorFreeLoss

    model, batch = make_model(0), make_batch()
    preds = model(batch["img"])
    grads, losses = [], []
    for m in (0.0, 0.3):
        fam = AnchorFreeLoss(model)
        CoTeachCriterion(fam, None, CoTeachConfig(miss_rate=m))  # the criterion hands the prior to its families
        assert fam.miss_rate == m
        d = fam.decode(preds)
        d.pred_scores.retain_grad()
        a = fam.assign(d, batch)
        loss, _ = fam.masked_loss(d, a)
        loss[1].backward(retain_graph=True)
        grads.append(d.pred_scores.grad.clone())
        losses.append(loss.detach())
    assert torch.equal(losses[0][[0, 2]], losses[1][[0, 2]])  # box and DFL terms: unchanged
    ts, fg = a.target_scores, a.fg
    assert torch.equal(grads[0][~fg], grads[1][~fg])  # background: taught exactly as before
    # at the positives, BCE's gradient (p - t) · gain / mass moves by -(t' - t) · gain / mass; the mass is unscaled
    step = -(unbiased_targets(ts, 0.3) - ts) * fam.hyp.cls / ts.sum().clamp(min=1)  # the upstream normaliser
    assert torch.allclose(grads[1][fg] - grads[0][fg], step[fg], atol=1e-6)
    assert float((unbiased_targets(ts, 0.3) - ts)[fg].abs().sum()) > 0  # the check above moved something


def test_pair_hands_the_prior_to_both_models():
    from tests.test_loss import make_model
    from yolov5_coteach.pair import CoTeachPair

    pair = CoTeachPair(make_model(0), make_model(1), CoTeachConfig(miss_rate=0.2))
    crit = pair.init_criterion()
    assert (crit.loss_f.miss_rate, crit.loss_g.miss_rate) == (0.2, 0.2)


def test_anchor_head_moves_only_the_positives_objectness_targets():
    from tests.test_anchor import _batch, _model
    from yolov5_coteach.anchor.loss import AnchorLoss

    model, batch = _model(3), _batch(3)
    preds = model(batch["img"])
    out = []
    for m in (0.0, 0.5):
        fam = AnchorLoss(model)
        fam.miss_rate = m
        p = [t.detach().requires_grad_(True) for t in preds]
        a = fam.assign(p, batch)
        loss, _ = fam.masked_loss(p, a)
        loss.sum().backward()
        out.append((loss.detach(), [t.grad for t in p], a))
    (l0, g0, a), (l1, g1, _) = out
    assert torch.equal(l0[[0, 2]], l1[[0, 2]]) and not torch.equal(l0[1], l1[1])  # box, cls as before; obj moved
    for lvl, (ga, gb) in enumerate(zip(g0, g1)):
        pos = torch.zeros(ga.shape[:4], dtype=torch.bool)
        pos[a.pos.indices[lvl]] = True
        assert torch.equal(ga[..., 4][~pos], gb[..., 4][~pos])  # background cells: the same objectness gradient
        assert torch.equal(ga[..., :4], gb[..., :4]) and torch.equal(ga[..., 5:], gb[..., 5:])
        if pos.any():
            assert (gb[..., 4][pos] <= ga[..., 4][pos] + 1e-9).all()  # a higher target: pushed up at least as hard
    assert any(not torch.equal(ga[..., 4], gb[..., 4]) for ga, gb in zip(g0, g1))
