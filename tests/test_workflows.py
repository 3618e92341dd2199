"""Co-teaching inside Ultralytics' own workflows: ``YOLO().train(trainer=...)``, callbacks, settings left alone,
fine-tuning a pair from our checkpoint, plots, and the fault drills (corrupt / foreign / unwritable checkpoints)."""

import csv
import errno

import pytest
import torch
import yaml

from yolov5_coteach.trainer import CoTeachTrainer, read_checkpoint

pytestmark = pytest.mark.slow

KW = dict(imgsz=64, batch=8, device="cpu", workers=0, exist_ok=True, noise_rate=0.3, pretrained=False)


@pytest.fixture(scope="module")
def api_run(tiny_demo, tmp_path_factory):
    """``YOLO("yolov5n.yaml").train(trainer=CoTeachTrainer, ...)`` with a user callback; the settings file watched."""
    from ultralytics import YOLO
    from ultralytics.utils import SETTINGS_FILE

    before = SETTINGS_FILE.read_bytes()
    seen = []
    model = YOLO("yolov5n.yaml")
    model.add_callback("on_fit_epoch_end", lambda tr: seen.append(dict(tr.metrics)))
    model.train(trainer=CoTeachTrainer, data=str(tiny_demo), epochs=2, project=str(tmp_path_factory.mktemp("api")),
                name="api", plots=True, **KW)
    return model, seen, before, SETTINGS_FILE.read_bytes()


def test_yolo_train_with_our_trainer_gives_the_cli_run(api_run):
    model, _, _, _ = api_run
    t = model.trainer
    assert isinstance(t, CoTeachTrainer)
    for f in ("best.pt", "last.pt", "best_g.pt", "last_g.pt"):
        assert (t.wdir / f).is_file(), f
    ct = yaml.safe_load(open(t.save_dir / "coteach.yaml"))
    assert ct["coteach_mode"] == "per-object" and ct["noise_rate"] == 0.3
    assert ct["ramp_epochs"] == 1  # the one default: half of the 2 epochs
    args = yaml.safe_load(open(t.save_dir / "args.yaml"))
    assert args["mode"] == "train" and "noise_rate" not in args
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))
    assert float(rows[-1]["train/rate"].strip()) == pytest.approx(0.3)
    assert type(model.model).__name__ == "DetectionModel"  # the YOLO object now holds f from best.pt


def test_callbacks_and_loggers_see_both_models(api_run):
    _, seen, _, _ = api_run
    assert len(seen) == 3  # two epochs, then the final validation of best.pt / best_g.pt
    for m in seen[:2]:
        assert "metrics/mAP50(B)" in m and "metrics_g/mAP50(B)" in m and "val/g_box_loss" in m
    assert "metrics/mAP50(B)" in seen[-1] and "metrics_g/mAP50(B)" in seen[-1]


def test_user_settings_file_is_untouched(api_run):
    _, _, before, after = api_run
    assert before == after


def test_results_png_draws_both_models(api_run):
    from yolov5_coteach.plots import pair_panels

    t = api_run[0].trainer
    assert (t.save_dir / "results.png").is_file()
    header = next(csv.reader(open(t.save_dir / "results.csv")))
    panels = dict(pair_panels(header))
    assert [c for c, _ in panels["metrics/mAP50-95(B)"]] == ["metrics/mAP50-95(B)", "metrics_g/mAP50-95(B)"]
    assert [c for c, _ in panels["train/box_loss"]] == ["train/box_loss", "train/g_box_loss"]
    assert [c for c, _ in panels["forget rate / kept share"]] == ["train/rate", "train/keep_f", "train/keep_g"]


def test_finetune_a_pair_from_our_checkpoint(api_run, tiny_demo, tmp_path):
    """``YOLO("best.pt").train(trainer=CoTeachTrainer)`` starts f from best.pt and g from the g stored inside it."""
    from ultralytics import YOLO

    best = api_run[0].trainer.best
    g_saved = read_checkpoint(best)["ema_g"].float().state_dict()
    start = {}

    def grab(tr):
        pair = tr.model
        start["f"] = {k: v.clone() for k, v in pair.model_f.state_dict().items()}
        start["g"] = {k: v.clone() for k, v in pair.model_g.state_dict().items()}

    model = YOLO(str(best))
    model.add_callback("on_pretrain_routine_end", grab)
    model.train(trainer=CoTeachTrainer, data=str(tiny_demo), epochs=1, project=str(tmp_path), name="ft",
                plots=False, **{**KW, "pretrained": True})
    k = next(k for k in g_saved if k.endswith("conv.weight"))
    assert torch.allclose(start["g"][k], g_saved[k])  # g from best.pt's g ...
    assert not torch.allclose(start["f"][k], start["g"][k])  # ... not a second copy of f
    assert (model.trainer.wdir / "best_g.pt").is_file()


def test_resume_refuses_corrupt_and_foreign_checkpoints(api_run, tmp_path):
    t = api_run[0].trainer
    bad = tmp_path / "last.pt"
    bad.write_bytes(t.last.read_bytes()[:5000])  # a checkpoint cut short
    with pytest.raises(ValueError, match="last.pt: not a readable checkpoint"):
        CoTeachTrainer(overrides={"resume": str(bad)})
    foreign = tmp_path / "plain.pt"
    ck = read_checkpoint(t.last)
    ck.pop("coteach")
    torch.save(ck, foreign)  # an ordinary Ultralytics checkpoint: no co-teaching settings
    with pytest.raises(ValueError, match="plain.pt: not a co-teaching checkpoint"):
        CoTeachTrainer(overrides={"resume": str(foreign)})
    with pytest.raises(ValueError, match="last_g.pt: not resumable"):
        CoTeachTrainer(overrides={"resume": str(t.last_g)})
    other = tmp_path / "other.pt"
    ck = read_checkpoint(t.last)
    ck["coteach"] = {**ck["coteach"], "score_target": "object"}  # a key of another version (session 26's, reverted)
    ck.update(epoch=0, optimizer={"state": {}})  # as a run's last.pt mid-training (the finished file is refused first)
    torch.save(ck, other)
    with pytest.raises(ValueError, match=r"other.pt: written with co-teaching keys .* \(score_target; saved values "
                                         r"score_target='object'\)"):
        CoTeachTrainer(overrides={"resume": str(other)})
    from yolov5_coteach.trainer import _read_coteach_from_ckpt

    old = tmp_path / "old.pt"  # a run of a version before the missed-object prior: no miss_rate key at all
    ck = read_checkpoint(t.last)
    ck["coteach"] = {k: v for k, v in ck["coteach"].items() if k != "miss_rate"}
    ck.update(epoch=0, optimizer={"state": {}})
    torch.save(ck, old)
    assert ck["coteach"]["coteach_mode"] == "per-object" and _read_coteach_from_ckpt(old)["miss_rate"] == 0.0
    ck["coteach"]["miss_rate"] = 0.25  # a saved prior is resumed as saved
    torch.save(ck, old)
    assert _read_coteach_from_ckpt(old)["miss_rate"] == 0.25


def test_full_disk_while_saving_keeps_the_previous_checkpoint(api_run, monkeypatch):
    from yolov5_coteach import trainer as trainer_mod

    t = api_run[0].trainer
    before = t.last.read_bytes()

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(trainer_mod, "atomic_write_bytes", full)
    assert t.save_model() is False  # reported (LOGGER.error), training would go on
    assert t.last.read_bytes() == before and read_checkpoint(t.last)["ema_g"] is not None


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    from yolov5_coteach.trainer import atomic_write_bytes

    p = tmp_path / "last.pt"
    p.write_bytes(b"old")
    monkeypatch.setattr("os.replace", lambda *a: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
    with pytest.raises(OSError):
        atomic_write_bytes(p, b"new" * 1000)
    assert p.read_bytes() == b"old" and [x.name for x in tmp_path.iterdir()] == ["last.pt"]
