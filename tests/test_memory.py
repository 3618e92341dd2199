"""Selection memory (``select_memory``, issue 12): the running mean by hand, the ranking on it, the box ids through
Ultralytics' augmentation, and a short run that saves and resumes the memory."""

import numpy as np
import pytest
import torch
import yaml

from yolov5_coteach.config import CoTeachConfig
from yolov5_coteach.criterion import CoTeachCriterion, select_over_batch
from yolov5_coteach.memory import SelectionMemory, split_box_ids, update_running_mean

from test_criterion import FakeFamily


def test_running_mean_then_moving_average_by_hand():
    # readings 3, 6, 9 of one box: the plain mean is 3, 4.5, 6; with β = 0.5 the step is max(0.5, 1/n):
    # 3, 3 + (6 − 3)·0.5 = 4.5, 4.5 + (9 − 4.5)·0.5 = 6.75
    for decay, want in ((1.0, [3.0, 4.5, 6.0]), (0.5, [3.0, 4.5, 6.75])):
        mean, count = torch.zeros(1), torch.zeros(1, dtype=torch.long)
        got = [float(update_running_mean(mean, count, torch.tensor([0]), torch.tensor([v]), decay)) for v in (3, 6, 9)]
        assert got == pytest.approx(want)
        assert count.tolist() == [3]


def test_duplicates_count_once_and_rows_without_id_or_value_change_nothing():
    mean, count = torch.zeros(3), torch.zeros(3, dtype=torch.long)
    out = update_running_mean(mean, count, torch.tensor([1, 1, -1, 2]), torch.tensor([2.0, 6.0, 5.0, float("nan")]))
    assert out[:3].tolist() == [4.0, 4.0, 5.0] and out[3].isnan()  # box 1 read twice: one reading of 4
    assert count.tolist() == [0, 1, 0] and mean.tolist() == [0.0, 4.0, 0.0]
    with pytest.raises(ValueError, match="decay"):
        SelectionMemory(decay=0.0)


def test_memory_grows_and_round_trips():
    mem = SelectionMemory(1.0)
    mem.update(torch.tensor([2]), torch.tensor([1.0]))
    assert len(mem) == 3
    other = SelectionMemory(1.0)
    other.load_state_dict(mem.state_dict())
    assert other.update(torch.tensor([2]), torch.tensor([3.0])).tolist() == [2.0]


def test_ranking_on_the_memory_keeps_an_early_doubt():
    # 8 boxes, rate 0.25: keep 6, drop 2. Batch 1: the peer finds boxes 6 and 7 costly. Batch 2 (same boxes): it has
    # learned box 7 (0.5) and one view made box 5 costly (3.0). This batch alone drops 5 and 6; the means
    # (1.0, 1.05, 1.1, 1.15, 1.2, 2.0, 2.75, 4.25) drop 6 and 7.
    cfg = CoTeachConfig(select_balance="none")
    valid, zero, ids = torch.ones(8, dtype=torch.bool), torch.zeros(8), torch.arange(8)
    first = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 4.0, 8.0])
    second = torch.tensor([1.0, 1.1, 1.2, 1.3, 1.4, 3.0, 1.5, 0.5])
    mem = SelectionMemory(1.0)
    for scores, want in ((first, [6, 7]), (second, [6, 7])):
        keep = select_over_batch({"box": zero, "cls": scores}, valid, 0.25, cfg, ids=ids, memory=mem)
        assert (~keep).nonzero().view(-1).tolist() == want
    alone = select_over_batch({"box": zero, "cls": second}, valid, 0.25, cfg)
    assert (~alone).nonzero().view(-1).tolist() == [5, 6]
    # the memory holds the ranked score, λ_cls · l_cls (0.3 ×)
    assert mem.mean[:8].tolist() == pytest.approx([0.3 * v for v in (1.0, 1.05, 1.1, 1.15, 1.2, 2.0, 2.75, 4.25)])


def test_criterion_remembers_boxes_by_id_not_by_position():
    # rate 0.25: each model keeps 3 of 4 objects. Batch 1 (ids 10..13): g finds id 13 (row 3) costly, so f drops it.
    # Batch 2 holds the same boxes in another order (ids 13, 11, 12, 10): g now finds row 2 (id 12) costly (3.0) and
    # id 13 (row 0) fine. Alone that drops row 2; the means (id 13: 4, id 12: 1.5) drop row 0, i.e. id 13 again.
    f = FakeFamily(torch.zeros(4))
    g = FakeFamily(torch.tensor([0.0, 0.0, 0.0, 8.0]))
    crit = CoTeachCriterion(f, g, CoTeachConfig(mine_conf=None, class_correct=0.0, select_memory=1.0))
    crit.rate = 0.25
    crit(None, None, {"box_id": torch.tensor([10, 11, 12, 13])})
    assert f.seen[0].tolist() == [[True, True, False, False], [True, False, False, False]]  # row 3: image 1 anchor 2
    g.opinion = torch.tensor([0.0, 0.0, 3.0, 0.0])
    crit(None, None, {"box_id": torch.tensor([13, 11, 12, 10])})
    assert f.seen[0].tolist() == [[False, True, False, False], [True, False, True, False]]  # row 0 dropped
    assert crit.memory["f"].count[10:14].tolist() == [2, 2, 2, 2] and crit.memory["g"].count[10:14].sum() == 8
    # without ids (a batch not from the train loader) the same criterion ranks this batch alone
    crit(None, None, {})
    assert f.seen[0].tolist() == [[True, True, False, False], [False, False, True, False]]


def test_capped_to_rate_zero_the_memory_still_reads_every_box_and_nothing_is_dropped():
    # rate_cap=mixture fits the cap on the memory's means; a cap of 0 must not freeze the memory, or it could never
    # lift again: at rate 0 the peer's scores are still folded in (0.3 x its cls loss), no box is dropped
    f = FakeFamily(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    g = FakeFamily(torch.tensor([2.0, 4.0, 6.0, 8.0]))
    crit = CoTeachCriterion(f, g, CoTeachConfig(mine_conf=None, class_correct=0.0, select_memory=1.0,
                                                  rate_cap="mixture"))
    crit.rate = 0.0
    crit(None, None, {"box_id": torch.tensor([0, 1, 2, 3])})
    assert f.seen == (None, None) and g.seen == (None, None)
    assert crit.memory["f"].mean.tolist() == pytest.approx([0.6, 1.2, 1.8, 2.4])  # g's readings of f's boxes
    assert crit.memory["g"].mean.tolist() == pytest.approx([0.3, 0.6, 0.9, 1.2])
    assert crit.memory["f"].count.tolist() == [1, 1, 1, 1]
    assert len(crit.pop_scores()) == 0  # the trainer reads the memory, not a second copy of the scores


def test_memory_cap_grows_with_the_separation_of_the_modes():
    from yolov5_coteach.schedule import MEMORY_SEPARATION, mixture_cap, mixture_separation

    rng = np.random.default_rng(0)
    lo, hi = MEMORY_SEPARATION
    one = rng.lognormal(0.0, 0.1, 1000)  # clean labels: one mode of means near 1
    far = np.r_[rng.lognormal(0.0, 0.1, 700), rng.lognormal(0.6, 0.1, 300)]  # 30 % far out (D ≈ 6)
    near = np.r_[rng.lognormal(0.0, 0.1, 700), rng.lognormal(0.15, 0.1, 300)]  # the same 30 %, overlapping
    d1, _ = mixture_separation(one)
    d3, w3 = mixture_separation(far)
    d2, w2 = mixture_separation(near)
    assert d1 < lo and mixture_cap(one, lo, hi) == 0.0
    assert d3 > hi and mixture_cap(far, lo, hi) == pytest.approx(w3) and w3 == pytest.approx(0.3, abs=0.02)
    assert lo < d2 < hi and mixture_cap(near, lo, hi) == pytest.approx(w2 * (d2 - lo) / (hi - lo))
    assert mixture_cap(near) == 0.0  # the hard bar (per-batch scores) gives nothing below D = 2
    with pytest.raises(ValueError, match="full_separation"):
        mixture_cap(near, 2.0, 1.0)


def test_a_resumed_run_reads_its_saved_memory_before_the_criterion_is_built():
    from types import SimpleNamespace

    from yolov5_coteach.memory import trainer_memory

    state = {s: {"decay": 1.0, "mean": torch.tensor([0.5, 2.0]), "count": torch.tensor([1, 3])} for s in ("f", "g")}
    loader = SimpleNamespace(dataset=SimpleNamespace(box_id_start={"a.jpg": 0}))
    resumed = SimpleNamespace(model=SimpleNamespace(criterion=None, memory_state=state), train_loader=loader)
    mems, starts = trainer_memory(resumed)  # what the first resumed epoch's cap is fitted on
    assert starts == {"a.jpg": 0} and mems["g"][0].tolist() == [0.5, 2.0] and mems["g"][1].tolist() == [1, 3]
    fresh = SimpleNamespace(model=SimpleNamespace(criterion=None, memory_state=None), train_loader=loader)
    assert trainer_memory(fresh) is None


def test_memory_settings_are_checked():
    with pytest.raises(ValueError, match="select_memory"):
        CoTeachConfig(select_memory=1.5)
    with pytest.raises(ValueError, match="select: object"):
        CoTeachConfig(select_memory=1.0, select="anchor")
    with pytest.raises(ValueError, match="drop_terms: all"):
        CoTeachConfig(select_memory=1.0, drop_terms="split")
    assert CoTeachConfig(select_memory=1.0, coteach_mode="per-image").select_memory == 1.0  # ignored there
    # the memory's own budget: rate_cap defaults to mixture with it (on its means), to the paper's none without it
    assert CoTeachConfig(select_memory=1.0).rate_cap == "mixture" and CoTeachConfig().rate_cap == "none"
    assert CoTeachConfig(select_memory=1.0, rate_cap="none").rate_cap == "none"
    assert CoTeachConfig(select_memory=1.0, coteach_mode="per-image").rate_cap == "none"


def test_box_ids_survive_mosaic_and_name_the_right_label(tmp_path, tiny_demo):
    from yolov5_coteach.compat import build_yolo_dataset, get_cfg
    from yolov5_coteach.ignore_regions import IgnoreRegionDataset, split_ignore_rows

    root = tiny_demo.parent / "demo"
    names = yaml.safe_load(tiny_demo.read_text())["names"]
    cfg = get_cfg(overrides={"imgsz": 64, "mosaic": 1.0, "fliplr": 0.5, "degrees": 5.0})
    ds = build_yolo_dataset(cfg, str(root / "images" / "train"), 8,
                            {"names": names, "nc": len(names), "channels": 3}, mode="train")
    ds = IgnoreRegionDataset.from_dataset(ds)
    n = ds.enable_box_ids()
    classes = torch.cat([torch.as_tensor(lb["cls"]).view(-1) for lb in ds.labels])
    assert n == len(classes) > 0
    batch = split_box_ids(split_ignore_rows(ds.collate_fn([ds[i] for i in range(8)])))
    ids = batch["box_id"]
    assert batch["cls"].shape == (len(ids), 1) and (ids >= 0).all() and (ids < n).all()
    assert torch.equal(classes[ids], batch["cls"].view(-1))  # each row's id points at a label of its class
    assert len(ids.unique()) > 8  # boxes of several images (mosaic)


@pytest.mark.slow
@pytest.mark.parametrize("cfg", ["yolov5n.yaml", "yolov5n-anchor.yaml"])
def test_training_saves_the_memory_in_last_only_and_resume_restores_it(tiny_demo, tmp_path, cfg):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.trainer import CoTeachTrainer

    args = get_args_parser().parse_args([
        "--data", str(tiny_demo), "--project", str(tmp_path), "--cfg", cfg, "--imgsz", "64",
        "--batch-size", "8", "--device", "cpu", "--workers", "0", "--no-plots", "--exist-ok", "--noise-rate", "0.3",
        "--ramp-epochs", "1", "--epochs", "3", "--name", "m", "--select-memory", "1",
        "--rate-cap", "none"])  # the paper's schedule: drops from epoch 1 (the cap would wait for separated means)
    t = CoTeachTrainer(overrides=resolve_overrides(args))

    def interrupt(tr):
        raise KeyboardInterrupt  # right after the first checkpoint

    t.add_callback("on_model_save", interrupt)
    with pytest.raises(KeyboardInterrupt):
        t.train()
    w = t.save_dir / "weights"
    saved = torch.load(w / "last.pt", weights_only=False)["select_memory"]
    n_boxes = sum(len(lb["cls"]) for lb in t.train_loader.dataset.labels)
    for side in ("f", "g"):  # 64-px mosaic crops of 16 images in 2 batches: about half the boxes read in epoch 1
        assert len(saved[side]["count"]) <= n_boxes and (saved[side]["count"] > 0).sum() >= 0.25 * n_boxes
    assert "select_memory" not in torch.load(w / "best.pt", weights_only=False)
    t2, after = _resume_for_one_batch(w / "last.pt", "memory", "f")
    before = saved["f"]["count"]
    after = after[:len(before)]
    assert (after >= before).all() and (after - before).max() == 1 and (after > before).any()
    import pandas as pd  # the review queue ranks what the selection ranked: the running means

    rows = pd.read_csv(t.save_dir / "results.csv")  # the noise probe ran on the means too (tiny_demo has noise.json)
    assert 0.0 <= float(rows["noise/precision_f"].iloc[-1]) <= 1.0
    lab = (r := pd.read_csv(t2.save_dir / "review.csv"))[r.kind == "label"]
    read = lab.memory_f.notna()
    assert read.mean() > 0.25 and (lab.score_f[read] - lab.memory_f[read]).abs().max() < 1e-4
    assert not lab.dropped_f[~read].any() and lab.dropped_f[read].any()


@pytest.mark.slow
def test_extent_memory_is_saved_in_last_only_and_resume_restores_it(tiny_demo, tmp_path):
    """``extent_memory`` (without ``select_memory``): the batches carry box ids, the pair's readings of each box are
    in ``last.pt`` (not ``best.pt``) and a resumed run goes on from them."""
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.trainer import CoTeachTrainer

    args = get_args_parser().parse_args([
        "--data", str(tiny_demo), "--project", str(tmp_path), "--imgsz", "64", "--batch-size", "8", "--device", "cpu",
        "--workers", "0", "--no-plots", "--exist-ok", "--noise-rate", "0.3", "--ramp-epochs", "1", "--epochs", "3",
        "--name", "x", "--extent-iou", "0.01", "--extent-conf", "0.001", "--extent-memory", "0.9"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    t.add_callback("on_model_save", lambda tr: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        t.train()
    assert t.model.criterion.memory is None  # the selection itself ranks this batch's scores
    w = t.save_dir / "weights"
    saved = torch.load(w / "last.pt", weights_only=False)["extent_memory"]
    n_boxes = sum(len(lb["cls"]) for lb in t.train_loader.dataset.labels)
    for side in ("f", "g"):
        count = saved[side]["count"]
        assert len(count) <= n_boxes and (count > 0).sum() >= 0.25 * n_boxes
        assert ((saved[side]["mean"] >= 0) & (saved[side]["mean"] <= 1)).all()  # a share of readings
    assert "extent_memory" not in torch.load(w / "best.pt", weights_only=False)
    _, after = _resume_for_one_batch(w / "last.pt", "extent_memory", "g")
    before = saved["g"]["count"]
    after = after[:len(before)]
    assert (after >= before).all() and (after - before).max() == 1 and (after > before).any()


def _resume_for_one_batch(last, attr: str, side: str):
    """Resume the run of ``last`` for one batch; the trainer and side's read counts of the criterion's memory ``attr``
    (``memory`` or ``extent_memory``) once that batch's loss has run: the saved counts plus this batch's readings."""
    from yolov5_coteach.trainer import CoTeachTrainer

    t2 = CoTeachTrainer(overrides={"resume": str(last)})
    got = {}

    def grab(tr):
        if "count" not in got:
            got["count"] = getattr(tr.model.criterion, attr)[side].count.clone()
            tr.stop = True

    t2.add_callback("on_train_batch_end", grab)
    t2.train()
    return t2, got["count"]
