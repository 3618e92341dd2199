"""The anchor-based YOLOv5 head and its ported loss (layer 2: a tiny model, fixed tensors)."""

from types import SimpleNamespace

import pytest
import torch

from tests.upstream.yolov5_loss import ComputeLoss as UpstreamComputeLoss
from yolov5_coteach.anchor import AnchorDetectionModel, ComputeLoss, scaled_gains

IMGSZ = 64


def _model(nc):
    torch.manual_seed(0)
    m = AnchorDetectionModel("yolov5n-anchor.yaml", nc=nc, verbose=False)
    m.args = SimpleNamespace(box=0.05, cls=0.3, imgsz=IMGSZ)
    return m


def _batch(nc):
    # image 0: a box, a second box centred in the same cell (two targets on one cell), a box whose centre sits on a
    # cell border (x = 0.25 -> grid x 2.0 on P3, so no left neighbour, and the neighbour rule on the others), and a
    # 60 px-wide 2 px-high sliver (w/h ratio far beyond anchor_t 4 for every anchor: rejected on every level);
    # image 1: no targets (an empty image); image 2: one large box.
    rows = [(0, 0, 0.50, 0.50, 0.30, 0.40), (0, nc - 1, 0.51, 0.51, 0.10, 0.12), (0, 0, 0.25, 0.40, 0.20, 0.20),
            (0, nc - 1, 0.50, 0.80, 0.94, 0.03), (2, 0, 0.60, 0.40, 0.70, 0.60)]
    t = torch.tensor(rows)
    return {"batch_idx": t[:, 0], "cls": t[:, 1:2], "bboxes": t[:, 2:], "img": torch.rand(3, 3, IMGSZ, IMGSZ)}


def _upstream(model):
    gb, gc, go = scaled_gains(0.05, 0.3, 0.7, model.model[-1].nc, 3, IMGSZ)  # upstream train.py scales its hyp
    head = model.model[-1]
    shim = SimpleNamespace(anchors=head.anchor_wh, na=head.na, nc=head.nc, nl=head.nl, stride=head.stride)
    ref = SimpleNamespace(hyp={"box": gb, "cls": gc, "obj": go, "cls_pw": 1.0, "obj_pw": 1.0, "fl_gamma": 0.0,
                               "anchor_t": 4.0}, model=[shim], parameters=model.parameters)
    return UpstreamComputeLoss(ref)


@pytest.mark.parametrize("nc", [3, 1])
def test_ported_loss_equals_upstream(nc):
    model = _model(nc)
    batch = _batch(nc)
    preds = model(batch["img"])
    ours, ours_items = ComputeLoss(model)(preds, batch)
    targets = torch.cat([batch["batch_idx"].view(-1, 1), batch["cls"], batch["bboxes"]], 1)
    ref, ref_items = _upstream(model)([p.clone() for p in preds], targets)
    # upstream returns (lbox + lobj + lcls) * bs and items (box, obj, cls)
    assert torch.allclose(ours.sum(), ref.sum(), rtol=1e-6, atol=1e-7)
    ours_items = torch.stack([ours_items[k] for k in ("box_loss", "obj_loss", "cls_loss")])
    assert torch.allclose(ours_items, ref_items, rtol=1e-6, atol=1e-7)
    if nc == 1:
        assert ours_items[2] == 0  # no class loss for a single class, as upstream


def test_build_targets_by_hand():
    """One target, class 1, centre (0.30, 0.55), size (0.25, 0.25) of a 64 px image.

    P3 (stride 8, 8x8 grid, anchors in grid units (1.25, 1.625), (2, 3.75), (4.125, 2.875)): the target is 2 x 2 grid
    units; its worse side ratios to the anchors, 1.6, 1.875 and 2.06, are all < anchor_t 4, so all 3 anchors match.
    Its centre is at grid (2.4, 4.4): x % 1 = 0.4 < 0.5 and x > 1 adds the left cell (x - 1), y % 1 = 0.4 < 0.5 the
    upper one (y - 1); from the far side 8 - 2.4 = 5.6 and 8 - 4.4 = 3.6 have fraction 0.6 >= 0.5, so no right or
    lower cell. Cells (gi, gj): own (2, 4), left (1, 4), upper (2, 3) -> 3 anchors x 3 cells = 9 positives on P3.
    """
    model = _model(3)
    batch = {"batch_idx": torch.tensor([0.0]), "cls": torch.tensor([[1.0]]),
             "bboxes": torch.tensor([[0.30, 0.55, 0.25, 0.25]])}
    loss = ComputeLoss(model)
    pos = loss.build_targets(model(torch.zeros(1, 3, IMGSZ, IMGSZ)), loss.targets_from_batch(batch, "cpu"))
    b, a, gj, gi = pos.indices[0]
    cells = sorted(set(zip(gi.tolist(), gj.tolist())))
    assert cells == [(1, 4), (2, 3), (2, 4)]
    assert len(b) == 9 and sorted(set(a.tolist())) == [0, 1, 2]
    assert pos.tcls[0].tolist() == [1] * 9 and pos.rows[0].tolist() == [0] * 9
    # tbox xy is relative to each positive's cell: (2.4 - 1, 4.4) for the left neighbour, etc.
    own = (gi == 2) & (gj == 4)
    assert torch.allclose(pos.tbox[0][own][0], torch.tensor([0.4, 0.4, 2.0, 2.0]), atol=1e-5)


def test_inference_layout_is_ultralytics():
    model = _model(3).eval()
    y, raw = model(torch.rand(2, 3, IMGSZ, IMGSZ))
    n = sum(3 * (IMGSZ // s) ** 2 for s in (8, 16, 32))
    assert y.shape == (2, 4 + 3, n)  # (B, 4 + nc, N), xywh pixels, class score x objectness
    assert (y[:, 4:] >= 0).all() and (y[:, 4:] <= 1).all()
    obj = raw[0][..., 4].sigmoid()
    cls = raw[0][..., 5:].sigmoid()
    assert torch.allclose(y[:, 4:, : raw[0][0, ..., 0].numel()].permute(0, 2, 1),
                          (cls * obj[..., None]).reshape(2, -1, 3), atol=1e-6)


def test_bias_init_and_anchor_order():
    import math

    from yolov5_coteach.anchor import AnchorDetect

    head = AnchorDetect(3, [[10, 13, 16, 30, 33, 23], [30, 61, 62, 45, 59, 119], [116, 90, 156, 198, 373, 326]],
                        (16, 32, 64))
    head.stride = torch.tensor([8.0, 16.0, 32.0])
    before = head.m[0].bias.detach().clone().view(3, -1)
    head.initialize_biases()
    delta = head.m[0].bias.detach().view(3, -1) - before
    assert torch.allclose(delta[:, 4], torch.tensor(math.log(8 / (640 / 8) ** 2)))  # 8 objects per 640² image
    assert torch.allclose(delta[:, 5:], torch.tensor(math.log(0.6 / (3 - 0.99999))))  # class prior 0.6 / nc
    assert torch.allclose(delta[:, :4], torch.zeros(3, 4))
    head.anchor_wh[:] = head.anchor_wh.flip(0)  # large anchors on the stride-8 level
    head.check_anchor_order()
    assert head.anchor_wh[0, 0].tolist() == [10.0, 13.0]  # flipped back to the stride order


def test_masked_loss_equals_computeloss_and_ignores_dropped_positives():
    from yolov5_coteach.anchor.loss import AnchorLoss

    model = _model(3)
    batch = _batch(3)
    preds = model(batch["img"])
    fam = AnchorLoss(model)
    a = fam.assign(preds, batch)
    full, _ = fam.masked_loss(preds, a)
    ref, _ = ComputeLoss(model)(preds, batch)
    assert torch.allclose(full * 3, ref, rtol=1e-5)  # nothing dropped = the ported (= upstream) loss
    # drop every positive of target row 4 (image 2's only box): its logits must get no gradient at all
    keep = a.fg_rows != 4
    p = [t.detach().requires_grad_(True) for t in preds]
    loss, _ = fam.masked_loss(p, a, keep)
    loss.sum().backward()
    b, an, gj, gi = (torch.cat([ix[k] for ix in a.pos.indices]) for k in range(4))
    lvl = torch.cat([torch.full_like(ix[0], i) for i, ix in enumerate(a.pos.indices)])
    for j in (~keep).nonzero().view(-1).tolist():
        g = p[lvl[j]].grad[b[j], an[j], gj[j], gi[j]]
        assert torch.count_nonzero(g) == 0  # box, objectness and class logits of a dropped positive: ignored
    # a kept positive still gets gradient, and background cells of image 2 are still taught as background
    j = keep.nonzero()[0, 0]
    assert torch.count_nonzero(p[lvl[j]].grad[b[j], an[j], gj[j], gi[j]]) > 0
    assert torch.count_nonzero(p[0].grad[2, :, 0, 0, 4]) > 0


def test_selection_terms_of_the_peer_at_my_positives():
    from yolov5_coteach.anchor.loss import AnchorLoss

    f, g = _model(3), _model(3)
    torch.manual_seed(1)
    for prm in g.parameters():
        prm.data.add_(0.01 * torch.randn_like(prm))
    batch = _batch(3)
    pf, pg = f(batch["img"]), g(batch["img"])
    fam = AnchorLoss(f)
    a_f, a_g = fam.assign(pf, batch), AnchorLoss(g).assign(pg, batch)
    assert torch.equal(a_f.fg_rows, a_g.fg_rows)  # one positive set for both models (targets and anchors only)
    terms = fam.selection_terms(pg, a_f, batch)
    assert set(terms) == {"box", "cls", "obj"} and all(v.shape == a_f.fg_rows.shape for v in terms.values())
    assert (terms["box"] >= 0).all() and (terms["box"] <= 2).all() and (terms["obj"] > 0).all()


@pytest.mark.parametrize("mode", ["ignore", "background", "positive"])
def test_drop_obj_modes(mode):
    from yolov5_coteach.anchor.loss import AnchorLoss

    model = _model(3)
    model.anchor_hyp = {"drop_obj": mode}
    batch = _batch(3)
    preds = model(batch["img"])
    fam = AnchorLoss(model)
    a = fam.assign(preds, batch)
    keep = a.fg_rows != 4  # drop image 2's only object: no kept positive shares its cells
    p = [t.detach().requires_grad_(True) for t in preds]
    fam.masked_loss(p, a, keep)[0].sum().backward()
    j = (~keep).nonzero()[0, 0]
    sizes = [len(ix[0]) for ix in a.pos.indices]
    lvl = next(i for i in range(3) if j < sum(sizes[: i + 1]))
    b, an, gj, gi = (a.pos.indices[lvl][k][j - sum(sizes[:lvl])] for k in range(4))
    g = p[lvl].grad[b, an, gj, gi]
    assert torch.count_nonzero(g[:4]) == 0 and torch.count_nonzero(g[5:]) == 0  # box and class: never trained
    logit = p[lvl][b, an, gj, gi, 4]
    if mode == "ignore":
        assert g[4] == 0
    elif mode == "background":
        assert g[4] > 0  # BCE against 0: gradient descent lowers the objectness logit
    else:  # positive: target = the detached IoU of its own box
        with torch.no_grad():
            iou = fam.pred_iou(p[lvl][b, an, gj, gi][None], a.pos.anchors[lvl][j - sum(sizes[:lvl])][None],
                               a.pos.tbox[lvl][j - sum(sizes[:lvl])][None]).clamp(0)
        assert torch.sign(g[4]) == torch.sign(logit.sigmoid() - iou[0])


def test_label_wh_uses_h_w_order():
    from yolov5_coteach.anchor.autoanchor import label_wh

    import numpy as np

    # a 100 high, 300 wide image at imgsz 600: scale 2; a box 0.1 wide, 0.5 high -> 0.1*300*2 = 60 wide, 0.5*100*2 = 100
    wh = label_wh([{"shape": (100, 300), "bboxes": np.array([[0.5, 0.5, 0.1, 0.5]])}], 600)
    assert wh.tolist() == [[60.0, 100.0]]


def test_autoanchor_refits_deterministically():
    import numpy as np

    from yolov5_coteach.anchor.autoanchor import anchor_metric, check_anchors

    rng = np.random.default_rng(3)
    # 64 px images, tall thin labels (3 x 50..60 px): a side ratio beyond 4 to every default anchor, so none fits
    labels = [{"shape": (64, 64), "bboxes": np.c_[rng.uniform(0.2, 0.8, (5, 2)), np.full((5, 1), 3 / 64),
                                                   rng.uniform(50, 60, (5, 1)) / 64]} for _ in range(20)]
    res = [check_anchors(_model(3).model[-1], labels, 64, seed=0) for _ in range(2)]
    assert res[0]["bpr"] < 0.98 and res[0]["changed"] and res[0]["bpr_new"] > res[0]["bpr"]
    assert torch.equal(res[0]["anchors"], res[1]["anchors"])  # same seed, same anchors
    from yolov5_coteach.anchor import autoanchor

    warned = []
    orig = autoanchor.LOGGER.warning
    autoanchor.LOGGER.warning = lambda msg: warned.append(msg)
    try:
        head = _model(3).model[-1]
        off = check_anchors(head, labels, 64, refit=False)
    finally:
        autoanchor.LOGGER.warning = orig
    assert any(f"BPR {off['bpr']:.3f} < 0.98" in w for w in warned)  # the figure is in the warning
    assert not off["changed"] and off["bpr"] == res[0]["bpr"]  # autoanchor off: reported (warned), not changed
    assert anchor_metric(torch.tensor([[3.0, 55.0]]), res[0]["anchors"].view(-1, 2))[0] == 1.0


def test_split_keep_in_the_anchor_head():
    from yolov5_coteach.anchor.loss import AnchorLoss

    model = _model(3)
    batch = _batch(3)
    fam = AnchorLoss(model)
    p = [t.detach().requires_grad_(True) for t in model(batch["img"])]
    a = fam.assign(p, batch)
    box_keep = a.fg_rows != 4  # image 2's box: box dropped, class and objectness kept
    loss, _ = fam.masked_loss(p, a, box_keep, None, torch.ones_like(box_keep))
    loss.sum().backward()
    sizes = [len(ix[0]) for ix in a.pos.indices]
    j = int((~box_keep).nonzero()[0, 0])
    lvl = next(i for i in range(3) if j < sum(sizes[: i + 1]))
    b, an, gj, gi = (a.pos.indices[lvl][k][j - sum(sizes[:lvl])] for k in range(4))
    g = p[lvl].grad[b, an, gj, gi]
    assert torch.count_nonzero(g[:4]) == 0  # no box regression
    assert g[4] != 0 and torch.count_nonzero(g[5:]) > 0  # still an object of its class
    # equal masks: exactly the joint drop
    q = [t.detach() for t in p]
    assert torch.allclose(fam.masked_loss(q, a, box_keep)[0], fam.masked_loss(q, a, box_keep, None, box_keep)[0])


def test_missed_objects_in_the_anchor_head():
    from yolov5_coteach.anchor.loss import AnchorLoss
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion

    f, g = _model(3), _model(3)
    batch = _batch(3)
    p = [t.detach().requires_grad_(True) for t in f(batch["img"])]
    with torch.no_grad():
        q = [t.detach().clone() for t in g(batch["img"])]
    for t in q:
        t[..., 4:] = 5.0  # g is sure of an object everywhere
    fam = AnchorLoss(f)
    conf = fam.confidence([t.detach() for t in p])
    tau = float(max(c.max() for c in conf)) * 0.99  # f is "confident" only at its single most confident cell
    crit = CoTeachCriterion(fam, AnchorLoss(g), CoTeachConfig(missed_conf=tau))
    crit.rate = 0.2
    loss, _ = crit(p, q, batch)
    loss[:3].sum().backward()
    top = [(c > tau).view(c.shape[0], c.shape[2], c.shape[3]) for c in conf]
    n_top = sum(int(t.sum()) for t in top)
    assert n_top >= 1
    for lvl, t in enumerate(top):
        grads = p[lvl].grad[..., 4].permute(0, 2, 3, 1)[t]  # (cells, na)
        a = fam.assign(p, batch)
        b, an, gj, gi = a.pos.indices[lvl]
        is_pos = torch.zeros_like(t)
        is_pos[b, gj, gi] = True
        assert torch.count_nonzero(grads[~is_pos[t]]) == 0  # both see an object there: no background gradient


def test_class_balance_in_the_anchor_head():
    # objects 0, 2, 4 are class 0 with the peer's class loss 10, 11, 12 at each of their positives; object 1 (class 2)
    # 0.1; object 3 (the sliver) has no positive. Rate 0.5 over the 4 objects with positives: one ranking keeps
    # ceil(2) = 2 (objects 1 and 0), per class class 0 keeps ceil(1.5) = 2 of its 3 (0 and 2) and class 2 its one.
    from yolov5_coteach.anchor.loss import AnchorLoss
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.criterion import CoTeachCriterion

    model = _model(3)
    batch = _batch(3)
    fam = AnchorLoss(model)
    a = fam.assign([t.detach() for t in model(batch["img"])], batch)
    per_object = torch.tensor([10.0, 0.1, 11.0, 0.0, 12.0])
    terms = {"box": torch.zeros(len(a.fg_rows)), "cls": per_object[a.fg_rows]}
    kept = {}
    for balance in ("none", "class"):
        crit = CoTeachCriterion(fam, fam, CoTeachConfig(select_balance=balance))
        crit.rate = 0.5
        keep, _, _ = crit.keep_masks(terms, a, batch["cls"])
        kept[balance] = sorted(set(a.fg_rows[keep[a.fg]].tolist()))
    assert 3 not in a.fg_rows.tolist()
    assert kept == {"none": [0, 1], "class": [0, 1, 2]}
