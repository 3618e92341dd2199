"""Mutual learning (``mutual``): the pure KL terms by hand, each loss family's term on a tiny model, the criterion."""

import math

import pytest
import torch

from tests.test_anchor import _batch as anchor_batch
from tests.test_anchor import _model as anchor_model
from tests.test_loss import make_batch, make_model
from yolov5_coteach.config import CoTeachConfig
from yolov5_coteach.loss import AnchorFreeLoss
from yolov5_coteach.mutual import bernoulli_kl, categorical_kl
from yolov5_coteach.pair import CoTeachPair


def _free_pair():
    """Two anchor-free models (seeds 0, 1) on ``make_batch()``: f, g, f's family, batch, both decoded, assignment."""
    f, g = make_model(0), make_model(1)
    fam = AnchorFreeLoss(f)
    batch = make_batch()
    d_f, d_g = fam.decode(f(batch["img"])), AnchorFreeLoss(g).decode(g(batch["img"]))
    return f, g, fam, batch, d_f, d_g, fam.assign(d_f, batch)


def _anchor_pair():
    """Two anchor-head models (seeds 0, 1) on the anchor tests' batch: (f's family, f's and g's outputs, assignment)."""
    from yolov5_coteach.anchor.loss import AnchorLoss

    f = anchor_model(3)
    torch.manual_seed(1)
    g = type(f)("yolov5n-anchor.yaml", nc=3, verbose=False)
    g.args = f.args
    batch = anchor_batch(3)
    fam = AnchorLoss(f)
    p_f, p_g = fam.decode(f(batch["img"])), fam.decode(g(batch["img"]))
    return fam, p_f, p_g, fam.assign(p_f, batch)


def test_bernoulli_kl_by_hand_and_its_gradient_is_the_gap_of_the_probabilities():
    x = torch.tensor([0.0, 2.0, -1.0], requires_grad=True)
    y = torch.tensor([0.0, 0.0, 1.0], requires_grad=True)
    kl = bernoulli_kl(x, y)
    p = 1 / (1 + math.exp(-2.0))  # σ(2), against q = 0.5
    assert kl[0].item() == pytest.approx(0.0, abs=1e-7)
    assert kl[1].item() == pytest.approx(0.5 * math.log(0.5 / p) + 0.5 * math.log(0.5 / (1 - p)), rel=1e-5)
    kl.sum().backward()
    assert torch.allclose(x.grad, torch.sigmoid(x.detach()) - torch.sigmoid(y.detach()))
    assert y.grad is None  # the peer side is a target, never trained through this term


def test_categorical_kl_by_hand_and_refuses_different_shapes():
    x = torch.tensor([[0.0, 0.0], [1.0, 3.0]])
    y = torch.tensor([[0.0, 2.0], [1.0, 3.0]])
    p = torch.softmax(y[0], 0)
    kl = categorical_kl(x, y)
    assert kl[0].item() == pytest.approx(float((p * (p / 0.5).log()).sum()), rel=1e-5)
    assert kl[1].item() == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="same architecture"):
        categorical_kl(x, y[:, :1])
    with pytest.raises(ValueError, match="same architecture"):
        bernoulli_kl(x, y[:1])


def test_anchor_free_term_is_zero_on_itself_and_trains_only_the_model_on_its_positives():
    f, g, fam, _, d_f, d_g, a = _free_pair()
    assert torch.count_nonzero(fam.mutual_loss(d_f, d_f, a)) == 0
    m = fam.mutual_loss(d_f, d_g, a)
    assert m[0] == 0 and m[1] > 0 and m[2] > 0
    m.sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in f.parameters())
    assert all(p.grad is None for p in g.parameters())
    # the edge term reads only this model's positives: a peer changed at a background anchor leaves it alone
    fg = a.fg
    bg = (~fg).nonzero()[0]
    pos = fg.nonzero()[0]
    for where, moves in ((bg, False), (pos, True)):
        distri = d_g.pred_distri.detach().clone()
        distri[where[0], where[1]] += torch.linspace(-3, 3, distri.shape[-1])
        peer = type(d_g)(distri, *(getattr(d_g, k).detach() for k in
                                   ("pred_scores", "pred_bboxes", "anchor_points", "stride_tensor", "imgsz")))
        dfl = fam.mutual_loss(d_f, peer, a)[2].item()
        assert (dfl != pytest.approx(m[2].item(), rel=1e-6)) == moves


def test_anchor_term_is_zero_on_itself_and_reads_objectness_everywhere_and_classes_at_positives():
    fam, p_f, p_g, a = _anchor_pair()
    assert torch.count_nonzero(fam.mutual_loss(p_f, p_f, a)) == 0
    m = fam.mutual_loss(p_f, p_g, a)
    assert m[0] == 0 and m[1] > 0 and m[2] > 0
    # the peer's class scores at a cell that is no positive do not count; its objectness there does
    b, an, gj, gi = a.pos.indices[0]
    taken = set(zip(b.tolist(), an.tolist(), gj.tolist(), gi.tolist()))
    cell = next(c for c in ((0, 0, y, x) for y in range(8) for x in range(8)) if c not in taken)
    for channel, term in ((5, 2), (4, 1)):
        q = [t.detach().clone() for t in p_g]
        q[0][cell + (channel,)] += 5.0
        other = fam.mutual_loss(p_f, q, a)
        assert (other[term].item() != pytest.approx(m[term].item(), rel=1e-6)) == (channel == 4)


def test_criterion_adds_the_ramped_term_once_the_forget_rate_is_on():
    f, g = make_model(0), make_model(1)
    batch = make_batch()
    base = CoTeachPair(f, g, CoTeachConfig(noise_rate=0.2, mine_conf=None))
    mut = CoTeachPair(f, g, CoTeachConfig(noise_rate=0.2, mine_conf=None, mutual=2.0))
    for rate in (0.0, 0.1):
        base.rate = mut.rate = rate
        l0, _ = base(batch)
        l1, _ = mut(batch)
        if rate == 0.0:  # the ramp is at 0: nothing is added
            assert torch.equal(l0, l1)
            continue
        fam_f, fam_g = AnchorFreeLoss(f), AnchorFreeLoss(g)
        d_f, d_g = fam_f.decode(f(batch["img"])), fam_g.decode(g(batch["img"]))
        w = 2.0 * rate / 0.2  # mutual × the ramp r_e / r̂
        extra = torch.cat([fam_f.mutual_loss(d_f, d_g, fam_f.assign(d_f, batch)),
                           fam_g.mutual_loss(d_g, d_f, fam_g.assign(d_g, batch))]) * w * batch["img"].shape[0]
        assert torch.allclose(l1 - l0, extra, rtol=1e-4, atol=1e-6)
        assert (l1 - l0)[[1, 2, 4, 5]].gt(0).all()


@pytest.mark.parametrize("value", [-0.1, 11.0])
def test_mutual_out_of_range_is_refused(value):
    with pytest.raises(ValueError, match="'mutual'"):
        CoTeachConfig(mutual=value)


def test_background_only_leaves_this_models_positives_to_their_labels():
    _, _, fam, _, d_f, d_g, a = _free_pair()
    full, bg = fam.mutual_loss(d_f, d_g, a), fam.mutual_loss(d_f, d_g, a, "background")
    tss = a.target_scores.sum().clamp(min=1)
    on_fg = (bernoulli_kl(d_f.pred_scores, d_g.pred_scores) * a.fg[..., None]).sum() / tss * fam.hyp.cls
    assert bg[1].item() == pytest.approx((full[1] - on_fg).item(), rel=1e-5) and bg[1] < full[1]
    assert bg[2] == full[2]  # the edge term is not a class term: unchanged
    # anchor head: no class term, objectness only off the positive cells
    afam, p_f, p_g, aa = _anchor_pair()
    m = afam.mutual_loss(p_f, p_g, aa, "background")
    assert m[2] == 0 and 0 < m[1] < afam.mutual_loss(p_f, p_g, aa)[1]
    b, an, gj, gi = aa.pos.indices[0]
    q = [t.detach().clone() for t in p_g]
    q[0][b[0], an[0], gj[0], gi[0], 4] += 5.0  # the peer changes its mind on a positive cell: nothing moves
    assert afam.mutual_loss(p_f, q, aa, "background")[1].item() == pytest.approx(m[1].item(), rel=1e-6)
    with pytest.raises(ValueError, match="mutual_where"):
        CoTeachConfig(mutual_where="positives")
