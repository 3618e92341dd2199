"""The criterion's peer masking with fake loss families: f is trained on what g finds clean, and vice versa."""

import pytest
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


def _cfg(**kw) -> CoTeachConfig:
    """Settings for the fake families, which have no detections to mine nor class probabilities to correct with
    (mining on a real pair: test_mining.py; class correction: test_correction.py)."""
    return CoTeachConfig(**{"mine_conf": None, "class_correct": 0.0, **kw})


def test_each_model_is_masked_by_its_peer():
    f = FakeFamily(torch.tensor([0.0, 0.0, 0.0, 5.0]))  # f thinks object 3 is noisy
    g = FakeFamily(torch.tensor([5.0, 0.0, 0.0, 0.0]))  # g thinks object 0 is noisy
    crit = CoTeachCriterion(f, g, _cfg(select="anchor"))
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
    crit = CoTeachCriterion(f, g, _cfg(coteach_mode="per-image"))
    crit.rate = 0.5  # 2 images -> keep 1
    crit(None, None, {})
    keep_f, ignore_f = f.seen
    assert ignore_f.tolist() == [[True] * 4, [False] * 4]  # background of a dropped image is ignored too
    assert keep_f.tolist() == [[False] * 4, [True, False, True, False]]


def test_class_balance_ranks_each_labelled_class_apart():
    # objects 0, 1 are class 0 (easy: g's loss 0.1, 0.2); objects 2, 3 class 1 (hard: 5, 6). Rate 0.5.
    # One ranking keeps ceil(0.5 * 4) = 2, the two easy ones, so class 1 loses every box;
    # per class each keeps ceil(0.5 * 2) = 1: objects 0 and 2.
    batch = {"cls": torch.tensor([[0.0], [0.0], [1.0], [1.0]])}
    keeps = {}
    for balance in ("none", "class"):
        f, g = FakeFamily(torch.zeros(4)), FakeFamily(torch.tensor([0.1, 0.2, 5.0, 6.0]))
        crit = CoTeachCriterion(f, g, _cfg(select_balance=balance))
        crit.rate = 0.5
        crit(None, None, batch)
        keeps[balance] = f.seen[0].tolist()
    # anchors: image 0 holds objects 0, 1; image 1 objects 2, 3
    assert keeps["none"] == [[True, True, False, False], [False, False, False, False]]
    assert keeps["class"] == [[True, False, False, False], [True, False, False, False]]


def test_class_balance_by_anchor_uses_each_positives_object_class():
    # anchor selection: a positive's group is its object's class (here every object one positive, same result)
    batch = {"cls": torch.tensor([[0.0], [0.0], [1.0], [1.0]])}
    f, g = FakeFamily(torch.zeros(4)), FakeFamily(torch.tensor([0.1, 0.2, 5.0, 6.0]))
    crit = CoTeachCriterion(f, g, _cfg(select="anchor", select_balance="class"))
    crit.rate = 0.5
    crit(None, None, batch)
    assert f.seen[0].tolist() == [[True, False, False, False], [True, False, False, False]]


def test_median_balance_drops_what_is_bad_for_its_class_without_a_quota():
    # 16 boxes, rate 0.125 -> keep ceil(14) = 14, drop 2. Class 0 (easy): six boxes at 1 and two outliers at 9;
    # class 1 (hard, clean): eight boxes at 10. One ranking drops two clean class-1 boxes (the largest raw losses);
    # a quota per class drops one class-0 outlier and one clean class-1 box; centring on the class median (1 and 10)
    # drops exactly the two outliers (9 / 1 = 9 against 10 / 10 = 1).
    from yolov5_coteach.criterion import select_over_batch

    cls_loss = torch.tensor([1.0] * 6 + [9.0, 9.0] + [10.0] * 8)
    groups = torch.tensor([0] * 8 + [1] * 8)
    valid = torch.ones(16, dtype=torch.bool)
    dropped = {}
    for balance in ("none", "class", "median"):
        cfg = CoTeachConfig(select_balance=balance)
        keep = select_over_batch({"box": torch.zeros(16), "cls": cls_loss}, valid, 0.125, cfg,
                                 None if balance == "none" else groups)
        dropped[balance] = (~keep).nonzero().view(-1).tolist()
    assert dropped == {"none": [14, 15], "class": [7, 15], "median": [6, 7]}


def test_judged_selection_drops_what_either_the_peer_or_the_frozen_judge_finds_costly():
    # 8 boxes of one class, rate 0.25 -> keep ceil(6) = 6, drop 2. The live peer finds box 6 costly (4.0) and has
    # learned box 7 (0.5); the frozen judge finds box 7 costly (10; its other scores tie at 2, broken by position).
    # Ranked in [0, 1]: live [1, 2, 3, 4, 5, 6, 7, 0] / 7, judge [0, 1, 2, 3, 4, 5, 6, 7] / 7; the larger rank is
    # [1, 2, 3, 4, 5, 6, 7, 7] / 7: boxes 6 and 7 go. The live peer alone drops 5 and 6.
    from yolov5_coteach.criterion import select_over_batch

    live = torch.tensor([1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 4.0, 0.5])
    judge = torch.tensor([2.0] * 7 + [10.0])
    valid = torch.ones(8, dtype=torch.bool)
    cfg = CoTeachConfig(select_balance="median")
    zero = torch.zeros(8)
    alone = select_over_batch({"box": zero, "cls": live}, valid, 0.25, cfg)
    judged = select_over_batch({"box": zero, "cls": live}, valid, 0.25, cfg, judge_term={"box": zero, "cls": judge})
    assert (~alone).nonzero().view(-1).tolist() == [5, 6]
    assert (~judged).nonzero().view(-1).tolist() == [6, 7]
    # a judge whose scores barely spread (0.90 ... 0.97, as an early model's do) is heard as much: ranks, not scores
    flat = torch.tensor([0.90, 0.91, 0.92, 0.93, 0.94, 0.95, 0.96, 0.97])
    judged = select_over_batch({"box": zero, "cls": live}, valid, 0.25, cfg, judge_term={"box": zero, "cls": flat})
    assert (~judged).nonzero().view(-1).tolist() == [6, 7]
    # with classes, each ranker is centred per class first: class 1's judge scores are all 5x (a hard class, not
    # noise), so each class loses its own boxes 6 and 7
    groups = torch.tensor([0] * 8 + [1] * 8)
    zero16, valid16 = torch.zeros(16), torch.ones(16, dtype=torch.bool)
    judged = select_over_batch({"box": zero16, "cls": torch.cat([live, live])}, valid16, 0.25, cfg, groups,
                               {"box": zero16, "cls": torch.cat([judge, judge * 5])})
    assert (~judged).nonzero().view(-1).tolist() == [6, 7, 14, 15]


class JudgedFamily(FakeFamily):
    """A fake family whose terms depend on whose predictions it reads: a judge's "output" is its name."""

    def __init__(self, opinion, judges):
        super().__init__(opinion)
        self.judges = judges  # name -> (M,) cls term of that judge

    def decode(self, preds):
        return preds if isinstance(preds, str) else super().decode(preds)

    def selection_terms(self, d, a, batch, signal):
        if isinstance(d, str):
            return {"box": torch.zeros(4), "cls": self.judges[d].clone(), "dfl": torch.zeros(4)}
        return super().selection_terms(d, a, batch, signal)


def test_criterion_ranks_each_model_by_the_peers_frozen_judge_too():
    # rate 0.5: each model keeps 2 of its 4 objects. g finds f's object 3 costly, g's judge f's object 1; f finds
    # g's object 0 costly, f's judge g's object 2. Ranks (in thirds): f by g [0, 1, 2, 3], by g's judge [0, 3, 1, 2]
    # -> max [0, 3, 2, 3]: f drops 1 and 3 (2 and 3 by g alone); g by f [3, 0, 1, 2], by f's judge [0, 1, 3, 2]
    # -> max [3, 1, 3, 2]: g drops 0 and 2 (0 and 3 by f alone)
    tables = {"jf": torch.tensor([0.1, 0.2, 9.0, 0.3]), "jg": torch.tensor([0.1, 9.0, 0.2, 0.3])}
    live_f, live_g = torch.tensor([5.0, 0.1, 0.2, 0.3]), torch.tensor([0.1, 0.2, 0.3, 5.0])
    fg = torch.tensor([[True, True, False, False], [True, False, True, False]])
    for mode, judges, want in (("max", ("jf", "jg"), {"f": [1, 3], "g": [0, 2]}),
                               ("max", None, {"f": [2, 3], "g": [0, 3]}),  # no judges taken yet
                               ("none", ("jf", "jg"), {"f": [2, 3], "g": [0, 3]})):  # judges there, not asked
        f, g = JudgedFamily(live_f, tables), JudgedFamily(live_g, tables)
        crit = CoTeachCriterion(f, g, _cfg(select_judges=mode, select_balance="none"))
        crit.rate = 0.5
        crit(None, None, {}, judge_preds=judges)
        dropped = {r: (~fam.seen[0][fg]).nonzero().view(-1).tolist() for r, fam in (("f", f), ("g", g))}
        assert dropped == want, (mode, judges)


def test_median_balance_without_classes_is_the_papers_ranking_and_class_balance_needs_them():
    keeps = {}
    for balance in ("none", "median"):
        f, g = FakeFamily(torch.zeros(4)), FakeFamily(torch.tensor([0.1, 5.0, 0.2, 6.0]))
        crit = CoTeachCriterion(f, g, _cfg(select_balance=balance))
        crit.rate = 0.5
        crit(None, None, {})
        keeps[balance] = f.seen[0].tolist()
    assert keeps["median"] == keeps["none"] == [[True, False, False, False], [True, False, False, False]]
    crit = CoTeachCriterion(FakeFamily(torch.zeros(4)), FakeFamily(torch.ones(4)), _cfg(select_balance="class"))
    crit.rate = 0.5
    try:
        crit(None, None, {})
    except ValueError as e:
        assert "select_balance=class needs the batch's classes" in str(e)
    else:
        raise AssertionError("no error without classes")


def test_drop_rule_both_drops_only_what_both_rankings_drop():
    # rate 0.5: each ranking drops 2 of the 4 objects. g ranks objects 0 and 3 worst, f ranks 2 and 3 worst.
    # The paper's rule: f loses 0 and 3 (g's verdict), g loses 2 and 3 (f's). 'both': only object 3, for both models.
    seen = {}
    for rule in ("peer", "both"):
        f, g = FakeFamily(torch.tensor([0.0, 0.0, 5.0, 6.0])), FakeFamily(torch.tensor([5.0, 0.0, 0.0, 6.0]))
        crit = CoTeachCriterion(f, g, _cfg(drop_rule=rule))
        crit.rate = 0.5
        _, items = crit(None, None, {"cls": torch.zeros(4, 1)})
        seen[rule] = (f.seen[0].tolist(), g.seen[0].tolist(), float(items["keep_f"]))
    # anchors: image 0 holds objects 0, 1 (anchors 0, 1); image 1 objects 2, 3 (anchors 0, 2)
    assert seen["peer"] == ([[False, True, False, False], [True, False, False, False]],
                            [[True, True, False, False], [False, False, False, False]], 0.5)
    assert seen["both"][:2] == ([[True, True, False, False], [True, False, False, False]],) * 2
    assert seen["both"][2] == 0.75


def test_drop_rule_both_with_split_terms_joins_each_group_apart():
    # box terms: g ranks object 1 worst, f ranks 1 too -> its box is dropped; class terms: g ranks 0, f ranks 2
    # -> no class term is dropped. Rate 0.25: each ranking drops 1 of 4.
    class SplitFamily(FakeFamily):
        def masked_loss(self, d, a, keep=None, ignore=None, keep_cls=None):
            self.seen = (keep, ignore, keep_cls)
            return torch.zeros(3), dict(zip(self.loss_names, torch.zeros(3)))

    f = SplitFamily(torch.tensor([0.0, 0.0, 5.0, 0.0]), box=torch.tensor([0.0, 9.0, 0.0, 0.0]))
    g = SplitFamily(torch.tensor([5.0, 0.0, 0.0, 0.0]), box=torch.tensor([0.0, 9.0, 0.0, 0.0]))
    crit = CoTeachCriterion(f, g, _cfg(drop_rule="both", drop_terms="split", select_balance="none"))
    crit.rate = 0.25
    crit(None, None, {})
    for fam in (f, g):
        keep_box, _, keep_cls = fam.seen
        assert keep_box.tolist() == [[True, False, False, False], [True, False, True, False]]
        assert keep_cls.tolist() == [[True, True, False, False], [True, False, True, False]]


def test_drop_rule_both_needs_object_selection():
    try:
        CoTeachConfig(drop_rule="both", select="anchor").validate()
    except ValueError as e:
        assert "drop_rule: both" in str(e) and "select: anchor" in str(e)
    else:
        raise AssertionError("anchor selection accepted")
    CoTeachConfig(drop_rule="both", coteach_mode="none").validate()  # other modes ignore it (Base runs share a hyp)


def test_rate_zero_drops_nothing():
    f, g = FakeFamily(torch.rand(4)), FakeFamily(torch.rand(4))
    crit = CoTeachCriterion(f, g, _cfg())
    crit.rate = 0.0
    crit(None, None, {})
    assert f.seen == (None, None) and g.seen == (None, None)


def test_max_rank_drops_box_and_class_outliers_where_the_lambda_sum_keeps_one():
    # g's view of f's 4 objects (one anchor each): object 1 has a bad box, object 2 a bad class.
    box = torch.tensor([0.1, 0.9, 0.2, 0.3])  # ranks 0, 1, 1/3, 2/3
    cls = torch.tensor([0.0, 0.1, 0.3, 0.25])  # ranks 0, 1/3, 1, 2/3 -> worse rank 0, 1, 1, 2/3
    f, g = FakeFamily(torch.zeros(4)), FakeFamily(cls, box)
    crit = CoTeachCriterion(f, g, _cfg(select_combine="max-rank", object_reduce="min"))
    crit.rate = 0.5  # keep 2 of 4 objects
    crit(None, None, {})
    assert f.seen[0].tolist() == [[True, False, False, False], [False, False, True, False]]  # objects 0 and 3
    # the paper's sum 0.05*box + 0.3*cls = 0.005, 0.075, 0.1, 0.09 keeps objects 0 and 1: the bad box stays in
    crit = CoTeachCriterion(f, g, _cfg(select_combine="sum"))
    crit.rate = 0.5
    crit(None, None, {})
    assert f.seen[0].tolist() == [[True, True, False, False], [False, False, False, False]]


class SplitFamily(FakeFamily):
    """A family that takes a separate class keep mask (drop_terms=split)."""

    def masked_loss(self, d, a, keep=None, ignore=None, keep_cls=None):
        self.seen = (keep, ignore, keep_cls)
        return torch.zeros(3), dict(zip(self.loss_names, torch.zeros(3)))


def test_split_drop_judges_box_and_class_apart():
    # g's view of f's 4 objects: object 1 has a loose box (class fine), object 3 a wrong class (box fine)
    box = torch.tensor([0.1, 0.9, 0.2, 0.1])
    cls = torch.tensor([0.1, 0.1, 0.2, 2.0])
    f, g = SplitFamily(torch.zeros(4)), SplitFamily(cls, box)
    crit = CoTeachCriterion(f, g, _cfg(drop_terms="split"))
    crit.rate = 0.25  # keep 3 of 4 per group
    _, items = crit(None, None, {})
    keep_box, ignore, keep_cls = f.seen
    # positives in fg order: (0,0)=obj 0, (0,1)=obj 1, (1,0)=obj 2, (1,2)=obj 3
    assert keep_box.tolist() == [[True, False, False, False], [True, False, True, False]]  # obj 1's box dropped
    assert keep_cls.tolist() == [[True, True, False, False], [True, False, False, False]]  # obj 3's class dropped
    assert ignore is None
    assert abs(float(items["keep_f"]) - 0.75) < 1e-6  # (3 + 3) / 2 of 4 positives
    # the paper's joint drop would remove obj 1 or obj 3 entirely and keep the other whole
    f2, g2 = SplitFamily(torch.zeros(4)), SplitFamily(cls, box)
    crit2 = CoTeachCriterion(f2, g2, _cfg())
    crit2.rate = 0.25
    crit2(None, None, {})
    assert f2.seen[2] is None and int(f2.seen[0].sum()) == 3


def test_split_drop_never_drops_a_group_without_selection_terms():
    f, g = SplitFamily(torch.zeros(4)), SplitFamily(torch.tensor([0.0, 0.0, 0.0, 3.0]), torch.tensor([9.0, 0, 0, 0]))
    crit = CoTeachCriterion(f, g, _cfg(drop_terms="split", select_loss="cls"))
    crit.rate = 0.25
    crit(None, None, {})
    keep_box, _, keep_cls = f.seen
    assert keep_box.sum() == 4  # box is no selection term: no box is judged, none dropped
    assert keep_cls.tolist() == [[True, True, False, False], [True, False, False, False]]


def test_rate_cap_collects_scores_even_at_rate_zero():
    f = FakeFamily(torch.tensor([0.0, 0.0, 0.0, 0.0]))
    g = FakeFamily(torch.tensor([1.0, 2.0, 3.0, 4.0]))  # g's class loss on f's objects 0..3
    crit = CoTeachCriterion(f, g, _cfg(rate_cap="mixture"))
    crit.rate = 0.0
    crit(None, None, {})
    assert f.seen == (None, None)  # nothing dropped at rate 0 ...
    seen = crit.pop_scores()
    # ... but both models' candidate scores were recorded: f's 4 objects as judged by g (0.3 x cls), then g's by f
    assert torch.allclose(seen[:4], 0.3 * torch.tensor([1.0, 2.0, 3.0, 4.0])) and len(seen) == 8
    assert len(crit.pop_scores()) == 0  # popped once


def test_rate_cap_records_the_centred_scores_under_median_balance():
    # the cap must read the scores the selection ranks: under select_balance=median, each over its class's median
    # (2 boxes per class here, under the 8 a class needs for its own median: all over the batch's, 0.6)
    f = FakeFamily(torch.tensor([0.0, 0.0, 0.0, 0.0]))
    g = FakeFamily(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    crit = CoTeachCriterion(f, g, _cfg(rate_cap="mixture", select_balance="median"))
    crit.rate = 0.0
    crit(None, None, {"cls": torch.tensor([[0.0], [0.0], [1.0], [1.0]])})
    assert torch.allclose(crit.pop_scores()[:4], torch.tensor([0.5, 1.0, 1.5, 2.0]))


def test_size_strata_groups_reach_the_selection():
    """``size_strata``: the balanced ranking's groups are class × size stratum at the trainer's edges; without edges
    (or at 1 stratum) they are the labelled classes, as before."""
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.loss import AnchorFreeLoss

    f, g, batch = make_model(0), make_model(1), make_batch()
    # the boxes' sides sqrt(w·h): 0.346, 0.3, 0.5, 0.2; classes 0, 2, 1, 1; one edge at 0.3 (0.3 itself is stratum 0)
    seen = []

    def build(strata, edges):
        crit = CoTeachCriterion(AnchorFreeLoss(f), AnchorFreeLoss(g),
                                CoTeachConfig(size_strata=strata, mine_conf=None, class_correct=0.0))
        crit.rate, crit.size_edges = 0.3, edges
        orig = crit.keep_masks
        crit.keep_masks = lambda terms, a, classes=None, *r: seen.append(classes) or orig(terms, a, classes, *r)
        return crit

    crit = build(2, torch.tensor([0.3]))
    assert crit.selection_groups(batch).tolist() == [1, 4, 3, 2]  # class * 2 + stratum
    crit(f(batch["img"]), g(batch["img"]), batch)
    assert [s.tolist() for s in seen] == [[1, 4, 3, 2]] * 2  # f's and g's selection
    seen.clear()
    build(1, None)(f(batch["img"]), g(batch["img"]), batch)
    assert all(torch.equal(s, batch["cls"]) for s in seen) and len(seen) == 2


def test_size_edges_and_strata_by_hand():
    from yolov5_coteach.selection import size_edges, strata_groups

    wh = torch.tensor([[0.1, 0.1], [0.2, 0.2], [0.4, 0.1], [0.3, 0.3], [0.6, 0.6], [0.8, 0.2]])  # sides .1 .2 .2 .3 .6 .4
    edges = size_edges(wh, 3)
    assert edges.tolist() == pytest.approx([0.2, 0.3 + (0.4 - 0.3) / 3])  # the 1/3 and 2/3 quantiles of the sides
    assert strata_groups(torch.tensor([0, 0, 0, 1, 1, 1]), wh, edges).tolist() == [0, 0, 0, 4, 5, 5]
    assert size_edges(wh, 1).numel() == 0 and torch.equal(strata_groups(torch.tensor([2]), wh[:1], torch.zeros(0)),
                                                          torch.tensor([2]))


def test_class_rates_give_back_a_share_of_each_class_drops():
    # 8 boxes, rate 0.5 -> the median ranking drops 4: two per class (each class's largest scores). With class 1's
    # scale 0.5 it keeps round(0.5 * 2) = 1 of its drops (the worse, box 7) and gets box 6 back; class 0 (scale 1)
    # loses both.
    from yolov5_coteach.criterion import select_over_batch

    cls_loss = torch.tensor([1.0, 1.0, 5.0, 6.0, 1.0, 1.0, 5.0, 6.0])
    classes = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
    valid = torch.ones(8, dtype=torch.bool)
    cfg = CoTeachConfig()
    terms = {"box": torch.zeros(8), "cls": cls_loss}
    plain = select_over_batch(terms, valid, 0.5, cfg, classes)
    scaled = select_over_batch(terms, valid, 0.5, cfg, classes, drop_scales=(classes, torch.tensor([1.0, 0.5])))
    assert (~plain).nonzero().view(-1).tolist() == [2, 3, 6, 7]
    assert (~scaled).nonzero().view(-1).tolist() == [2, 3, 7]
    none = select_over_batch(terms, valid, 0.5, cfg, classes, drop_scales=(classes, torch.tensor([0.0, 0.0])))
    assert bool(none.all())


class ProbsFamily(FakeFamily):
    """FakeFamily with three classes and fixed class probabilities at its positives (the class_rates readings)."""

    nc = 3

    def __init__(self, opinion, probs):
        super().__init__(opinion)
        self.probs = probs  # (M, 3) at the 4 positives (one per object)

    def peer_class_probs(self, d, a):
        return self.probs.clone()


def test_class_rates_read_the_pairs_confidence_and_scale_the_next_epochs_drops():
    # objects 0, 1 are class 0, read at 0.8 by both models; objects 2, 3 class 1, read at 0.2: each class's readings
    # fill one histogram bin of width 0.01, whose middle is its median (0.805, 0.205), so class 1's scale becomes
    # 0.205 / 0.805 = 0.255 once an epoch has 20 readings of each class. g finds objects 1 and 3 costly; at rate
    # 0.5 f drops both before the scales, then only object 1 (class 1 keeps round(0.255 * 1) = 0 of its one drop).
    probs = torch.tensor([[0.8, 0.1, 0.1], [0.8, 0.1, 0.1], [0.1, 0.2, 0.1], [0.1, 0.2, 0.1]])
    f = ProbsFamily(torch.zeros(4), probs)
    g = ProbsFamily(torch.tensor([0.1, 5.0, 0.1, 5.0]), probs)
    batch = {"cls": torch.tensor([[0.0], [0.0], [1.0], [1.0]])}
    crit = CoTeachCriterion(f, g, _cfg(class_rates="confidence", select_balance="none"))
    crit.rate = 0.5
    for _ in range(10):  # 10 batches x 2 sides x 2 boxes per class = 40 readings each
        crit(None, None, batch)
    before = f.seen[0].tolist()
    assert before == [[True, False, False, False], [True, False, False, False]]
    assert crit.class_hist.sum(1).tolist() == [40.0, 40.0, 0.0]
    scales = crit.update_class_scales()
    assert [round(v, 3) for v in scales.tolist()] == [1.0, 0.255, 1.0]  # class 2: no readings, unscaled
    assert float(crit.class_hist.sum()) == 0.0  # cleared for the next epoch
    crit(None, None, batch)
    assert f.seen[0].tolist() == [[True, False, False, False], [True, False, True, False]]


@pytest.mark.parametrize("p1, scale", [(0.2, 0.0), (0.5, 0.509)])
def test_class_rates_known_gates_the_ratio(p1, scale):
    # as above, with class 1 read at p1 (bin middle p1 + 0.005): its ratio to class 0's 0.805 is 0.255 (under the
    # gate's 0.5: no drops at all) or 0.627 ((0.627 - 0.5) / 0.25 = 0.509 of its drops)
    probs = torch.tensor([[0.8, 0.1, 0.1], [0.8, 0.1, 0.1], [0.1, p1, 0.1], [0.1, p1, 0.1]])
    f = ProbsFamily(torch.zeros(4), probs)
    g = ProbsFamily(torch.tensor([0.1, 5.0, 0.1, 5.0]), probs)
    batch = {"cls": torch.tensor([[0.0], [0.0], [1.0], [1.0]])}
    crit = CoTeachCriterion(f, g, _cfg(class_rates="known", select_balance="none"))
    crit.rate = 0.5
    for _ in range(10):
        crit(None, None, batch)
    assert [round(v, 3) for v in crit.update_class_scales().tolist()] == [1.0, scale, 1.0]
    crit(None, None, batch)
    # f's second image (the anchors of objects 2, 3, as in the test above): object 3 is given back where class 1
    # keeps round(scale * 1) = 0 of its one drop, and stays dropped at 0.509
    assert f.seen[0].tolist()[1] == [True, False, scale < 0.5, False]


def test_class_rates_need_per_object_mode():
    with pytest.raises(ValueError, match="class_rates"):
        CoTeachConfig(class_rates="confidence", coteach_mode="per-image")
    with pytest.raises(ValueError, match="class_rates"):
        CoTeachConfig(class_rates="mean")
