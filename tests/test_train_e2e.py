"""One short end-to-end run on a generated dataset, offline (STYLE.md §12, layer 3)."""

import csv

import cv2
import numpy as np
import pytest
import torch
import torchvision
import yaml

from yolov5_coteach.cli import get_args_parser, main, resolve_overrides
from yolov5_coteach.trainer import CoTeachTrainer

pytestmark = pytest.mark.slow

COMMON = ["--cfg", "yolov5n.yaml", "--imgsz", "64", "--batch-size", "8", "--device", "cpu", "--workers", "0",
          "--no-plots", "--exist-ok", "--noise-rate", "0.3", "--ramp-epochs", "1"]


def run(tmp_path, data, *extra):
    args = get_args_parser().parse_args(["--data", str(data), "--project", str(tmp_path), *COMMON, *extra])
    return main(args)


def test_writes_both_models_and_metrics(coteach_run):
    t = coteach_run
    w = t.save_dir / "weights"
    for f in ("best.pt", "last.pt", "best_g.pt", "last_g.pt"):
        assert (w / f).is_file(), f
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))
    assert len(rows) == 2
    cols = [c.strip() for c in rows[0]]
    for c in ("train/keep_f", "train/keep_g", "train/rate", "metrics/mAP50(B)", "metrics_g/mAP50(B)",
              "metrics_g/mAP50-95(B)", "val/g_box_loss", "val/box_loss"):
        assert c in cols, c
    # ramp 1 epoch: r_e = 0.3 from epoch 1 on, so about 70 % of positives are kept (object selection: +- a box)
    assert float(rows[1]["train/rate"]) == pytest.approx(0.3)
    assert 0.4 < float(rows[1]["train/keep_f"]) < 0.95
    ct = yaml.safe_load(open(t.save_dir / "coteach.yaml"))
    assert ct["noise_rate"] == 0.3 and ct["coteach_mode"] == "per-object"
    args = yaml.safe_load(open(t.save_dir / "args.yaml"))
    assert "noise_rate" not in args and "mode" in args  # Ultralytics' own 'mode' (train), not ours


def test_each_model_loads_alone_in_ultralytics(coteach_run, tiny_demo, tmp_path):
    from ultralytics import YOLO

    t = coteach_run
    f, g = YOLO(t.best), YOLO(t.best_g)
    sf = f.model.state_dict()
    sg = g.model.state_dict()
    assert any(not torch.equal(sf[k], sg[k]) for k in sf if sf[k].is_floating_point())  # two different models
    img = cv2.imread(str(next((tiny_demo.parent / "demo" / "images" / "val").glob("*.jpg"))))
    res = f.predict(img, imgsz=64, verbose=False)
    assert res[0].boxes is not None
    m = g.val(data=str(tiny_demo), imgsz=64, batch=8, plots=False, verbose=False, project=str(tmp_path))
    assert 0.0 <= m.box.map <= 1.0
    ts = f.export(format="torchscript", imgsz=64)
    assert ts and str(ts).endswith(".torchscript")


def test_auto_optimizer_never_picks_musgd(coteach_run):
    t = coteach_run
    opt = t.build_optimizer(t.model, name="auto", lr=0.01, momentum=0.9, decay=5e-4, iterations=20000)
    assert type(opt).__name__ == "SGD" and t.args.optimizer == "SGD"  # upstream would pick MuSGD here
    n_pair = sum(p.numel() for p in t.model.parameters())
    assert sum(p.numel() for g in opt.param_groups for p in g["params"]) == n_pair  # both models optimised
    with pytest.raises(ValueError, match="MuSGD"):
        t.build_optimizer(t.model, name="MuSGD")


def test_ddp_worker_takes_settings_from_the_pickled_pair(coteach_run):
    import cloudpickle

    t = coteach_run
    pair = cloudpickle.loads(cloudpickle.dumps(t.model))  # what a DDP worker receives
    w = CoTeachTrainer(overrides={"model": "yolov5n.yaml", "data": t.args.data, "project": str(t.save_dir.parent),
                                  "name": "w", "exist_ok": True, "device": "cpu", "imgsz": 64})
    assert w.coteach.noise_rate == 0.2  # a worker starts from defaults ...
    w.model = pair
    w.setup_model()
    assert w.coteach.noise_rate == 0.3 and w.model is pair  # ... and takes the run's settings from the pair


def test_resume_restores_both_models(tiny_demo, tmp_path):
    # stop after epoch 1 of 3 (as an interruption would), then resume from last.pt
    args = get_args_parser().parse_args(["--data", str(tiny_demo), "--project", str(tmp_path), *COMMON,
                                         "--epochs", "3", "--name", "r"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))

    def interrupt(tr):
        raise KeyboardInterrupt  # as Ctrl-C right after the first checkpoint

    t.add_callback("on_model_save", interrupt)
    with pytest.raises(KeyboardInterrupt):
        t.train()
    last = t.save_dir / "weights" / "last.pt"
    ck = torch.load(last, weights_only=False)
    assert ck["epoch"] == 0 and ck["ema_g"] is not None and ck["coteach"]["noise_rate"] == 0.3
    t2 = CoTeachTrainer(overrides={"resume": str(last)})
    t2.add_callback("on_train_start", lambda tr: setattr(tr, "_resumed_at", tr.start_epoch))
    t2.add_callback("on_train_epoch_start", lambda tr: setattr(tr, "stop", True))
    seen = {}

    def grab(tr):
        if "g" not in seen:  # EMA of g right after restore equals the saved ema_g
            seen["g"] = {k: v.clone() for k, v in tr.ema.ema.model_g.state_dict().items()}
            seen["rate"] = tr.model.rate

    t2.add_callback("on_train_batch_start", grab)
    t2.train()
    assert t2._resumed_at == 1 and t2.coteach.noise_rate == 0.3
    saved = ck["ema_g"].float().state_dict()
    k = next(k for k in saved if saved[k].is_floating_point() and saved[k].numel() > 10)
    assert torch.allclose(seen["g"][k], saved[k], atol=1e-3)
    assert seen["rate"] == pytest.approx(0.3)
    assert t2.optimizer.state  # optimizer state restored (momentum buffers exist before the first step)


def test_mode_none_trains_one_model(tiny_demo, tmp_path):
    t = run(tmp_path, tiny_demo, "--epochs", "1", "--name", "base", "--mode", "none")
    assert t.best.is_file() and not t.best_g.exists()
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))
    assert "train/keep_f" not in rows[0] and "metrics_g/mAP50(B)" not in rows[0]


def test_pair_at_rate_zero_trains_f_exactly_as_plain_training(tiny_demo, tmp_path):
    """At forget rate 0 with nothing refined and no missed-object prior, f is plain training: the same weights after 2 epochs, bit for bit. The
    pair's own passes between epochs (g's validation, the noise probe, which is on for the demo's noise record) build
    loaders and draw from Python's global ``random``, as the train augmentation does; they keep its state, so the pair
    sees the augmentations plain training sees (before session 49 they did not, and f's second epoch differed)."""
    from yolov5_coteach.trainer import read_checkpoint

    base = run(tmp_path, tiny_demo, "--epochs", "2", "--name", "base", "--mode", "none")
    # --miss-rate 0: the pair's missed-object prior (its default since session 59) changes the targets by design
    pair = run(tmp_path, tiny_demo, "--epochs", "2", "--name", "pair", "--noise-rate", "0", "--refine-every", "off",
               "--miss-rate", "0")
    assert pair.noise_probe is not None and pair.validator_g is not None  # the passes plain training does not make
    rows = {t: list(csv.DictReader(open(t.save_dir / "results.csv"))) for t in (base, pair)}
    assert [r["train/box_loss"] for r in rows[base]] == [r["train/box_loss"] for r in rows[pair]]
    sb, sp = (read_checkpoint(t.last)["model"].state_dict() for t in (base, pair))  # f's EMA (final: no "ema")
    assert sb.keys() == sp.keys()
    assert all(torch.equal(sb[k], sp[k]) for k in sb), [k for k in sb if not torch.equal(sb[k], sp[k])][:3]


@pytest.mark.parametrize("cfg", ["yolov5n.yaml", "yolov5n-anchor.yaml"])
def test_bad_input_is_skipped_not_fatal(tiny_demo, tmp_path, cfg):
    # both heads; copy the tiny dataset, then corrupt one image, put a class id >= nc in one label and a row outside [0,1] in another
    import shutil

    root = tmp_path / "bad"
    shutil.copytree(tiny_demo.parent / "demo", root, symlinks=False)
    imgs = sorted((root / "images" / "train").glob("*.jpg"))
    imgs[0].write_bytes(b"not a jpeg")
    (root / "labels" / "train" / f"{imgs[1].stem}.txt").write_text("7 0.5 0.5 0.2 0.2\n")
    (root / "labels" / "train" / f"{imgs[2].stem}.txt").write_text("0 1.5 0.5 0.2 0.2\n")
    (root / "labels" / "train" / f"{imgs[3].stem}.txt").write_text("")  # empty: an image with no objects
    data = tmp_path / "bad.yaml"
    data.write_text(yaml.safe_dump({"path": str(root), "train": "images/train", "val": "images/val",
                                    "names": {0: "car", 1: "person", 2: "sign"}}))
    t = run(tmp_path, data, "--epochs", "1", "--name", "bad", "--cfg", cfg)
    n_train = len(t.train_loader.dataset)
    assert n_train == len(imgs) - 3  # corrupt image, class 7 and out-of-range row skipped; empty label kept
    assert np.isfinite(float(t.loss))


def test_nan_loss_recovers_both_models_from_last(tiny_demo, tmp_path):
    args = get_args_parser().parse_args(["--data", str(tiny_demo), "--project", str(tmp_path), *COMMON,
                                         "--epochs", "3", "--name", "nan"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    state = {"injected": False, "epochs": []}

    def poison(tr):
        if tr.epoch == 1 and not state["injected"]:
            state["injected"] = True
            tr.loss = torch.tensor(float("nan"))

    t.add_callback("on_train_epoch_end", poison)
    t.add_callback("on_train_epoch_start", lambda tr: state["epochs"].append(tr.epoch))
    t.train()
    assert state["epochs"] == [0, 1, 1, 2]  # epoch 1 redone after restoring f, g, EMA and optimizer from last.pt
    assert t.best_g.is_file()


def test_demo_yaml_generates_its_dataset_on_first_use(tmp_path):
    from pathlib import Path

    from ultralytics.data.utils import check_det_dataset

    import yaml

    from yolov5_coteach.resources import resolve_config

    y = yaml.safe_load(open(resolve_config("demo.yaml", "data")))
    assert y["path"] == "coteach_demo"  # relative: Ultralytics puts it under its datasets_dir, never in the package
    y["path"] = str(tmp_path)  # ... here, the test's own folder
    (tmp_path / "demo.yaml").write_text(yaml.safe_dump(y))
    data = check_det_dataset(str(tmp_path / "demo.yaml"))
    assert Path(data["val"]).is_dir() and len(list(Path(data["train"]).glob("*.jpg"))) == 400
    assert (tmp_path / "demo" / "noise.json").is_file()
    assert data["names"] == {0: "car", 1: "person", 2: "sign"}


def test_noise_probe_columns(coteach_run):
    rows = list(csv.DictReader(open(coteach_run.save_dir / "results.csv")))
    for k in ("noise/precision_f", "noise/recall_g", "noise/recall_halluc_f", "noise/auroc_g"):
        assert k in rows[0], k
        assert 0.0 <= float(rows[-1][k]) <= 1.0 or rows[-1][k].strip() == "nan"
    assert coteach_run.noise_probe.skipped == 0  # every train image's boxes matched its noise tags


def test_pair_ensemble_validates_in_ultralytics(coteach_run, tiny_demo):
    from yolov5_coteach.ensemble import load_ensemble, validate

    t = coteach_run
    for kind in ("mean", "nms"):
        m = validate(load_ensemble([t.best, t.best_g], kind), str(tiny_demo), imgsz=64, batch=8)
        assert 0.0 <= m["metrics/mAP50-95(B)"] <= 1.0


def test_anchor_head_end_to_end(tiny_demo, tmp_path):
    """Both models of the paper's anchor-based YOLOv5 train; each loads alone, predicts and exports (torchscript)."""
    import subprocess
    import sys

    from ultralytics import YOLO

    t = run(tmp_path, tiny_demo, "--epochs", "1", "--name", "anchor", "--cfg", "yolov5n-anchor.yaml",
            "--set", "box=0.05", "cls=0.3", "--select-loss", "box+cls+obj")
    assert type(t.model.model_f).__name__ == "AnchorDetectionModel"
    assert t.best.is_file() and t.best_g.is_file()
    # a fresh interpreter: the pickled head class must import by name
    code = (f"from ultralytics import YOLO; m = YOLO({str(t.best_g)!r}); "
            "print(type(m.model).__name__, type(m.model.model[-1]).__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and "AnchorDetectionModel AnchorDetect" in out.stdout, out.stderr[-2000:]
    f = YOLO(t.best)
    img = torch.rand(1, 3, 64, 64)
    ts = f.export(format="torchscript", imgsz=64)
    eager = f.model.float().eval()(img)[0]
    exported = torch.jit.load(ts)(img)
    exported = exported[0] if isinstance(exported, (list, tuple)) else exported
    assert torch.allclose(eager, exported, atol=1e-4)
    import onnxruntime

    onnx_file = YOLO(t.best).export(format="onnx", imgsz=64, simplify=False)
    sess = onnxruntime.InferenceSession(onnx_file)
    y = sess.run(None, {sess.get_inputs()[0].name: img.numpy()})[0]
    assert y.shape == tuple(eager.shape) and np.abs(y - eager.detach().numpy()).max() < 1e-3
    m = YOLO(t.best).val(data=str(tiny_demo), imgsz=64, batch=8, plots=False, verbose=False, project=str(tmp_path))
    assert 0.0 <= m.box.map <= 1.0
    from yolov5_coteach.ensemble import load_ensemble, validate

    for kind in ("mean", "nms"):  # the ensemble module takes the anchor head's (B, 4 + nc, N) output as it is
        e = validate(load_ensemble([t.best, t.best_g], kind), str(tiny_demo), imgsz=64, batch=8)
        assert 0.0 <= e["metrics/mAP50-95(B)"] <= 1.0


def test_anchor_autoanchor_same_anchors_everywhere_and_not_on_resume(tmp_path):
    """Tall thin labels the default anchors cannot fit: AutoAnchor re-fits them in f, g and both EMAs; resume keeps
    the checkpoint's anchors."""
    from yolov5_coteach.demo import NAMES

    root = tmp_path / "thin"
    for split in ("train", "val"):
        (root / "images" / split).mkdir(parents=True)
        (root / "labels" / split).mkdir(parents=True)
        for i in range(8):
            img = np.full((64, 64, 3), 90, np.uint8)
            cv2.rectangle(img, (20 + i, 3), (22 + i, 60), (255, 255, 255), -1)  # 3 x 58 px: fits no default anchor
            cv2.imwrite(str(root / "images" / split / f"{i}.jpg"), img)
            (root / "labels" / split / f"{i}.txt").write_text(f"0 {(21.5 + i) / 64:.4f} {31.5 / 64:.4f} {3 / 64:.4f} {58 / 64:.4f}\n")
    y = tmp_path / "thin.yaml"
    y.write_text(yaml.safe_dump({"path": str(root), "train": "images/train", "val": "images/val", "names": NAMES}))
    args = get_args_parser().parse_args(["--data", str(y), "--project", str(tmp_path), *COMMON, "--epochs", "2",
                                         "--name", "aa", "--cfg", "yolov5n-anchor.yaml", "--set", "mosaic=0"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    t.add_callback("on_model_save", lambda tr: (_ for _ in ()).throw(KeyboardInterrupt))  # stop after epoch 1
    with pytest.raises(KeyboardInterrupt):
        t.train()
    assert t.autoanchor_result["changed"] and t.args.box == 0.05 and t.args.cls == 0.3  # the anchor head's gains
    pair, ema = t.model, t.ema.ema
    ref = pair.model_f.model[-1].anchor_wh
    for h in (pair.model_g.model[-1], ema.model_f.model[-1], ema.model_g.model[-1]):
        assert torch.equal(h.anchor_wh, ref)
    saved = torch.load(t.last, map_location="cpu", weights_only=False)
    assert torch.allclose(saved["ema_g"].model[-1].anchor_wh.float(), ref, rtol=1e-3)
    r = CoTeachTrainer(overrides={"resume": str(t.last)})
    r.train()  # resume: no second AutoAnchor, the checkpoint's anchors kept
    assert r.autoanchor_result is None and r.args.box == 0.05
    assert torch.allclose(r.model.model_g.model[-1].anchor_wh, ref, rtol=1e-3)


def test_rate_cap_limits_the_forget_rate(tiny_demo, tmp_path):
    from yolov5_coteach.schedule import forget_rate

    t = run(tmp_path, tiny_demo, "--epochs", "3", "--name", "cap", "--rate-cap", "mixture")
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))
    get = lambda r, k: float(next(v for c, v in r.items() if c.strip() == k))  # noqa: E731
    for e, r in enumerate(rows, 1):
        assert get(r, "train/rate") == pytest.approx(min(forget_rate(e, 0.3, 1), get(r, "train/rate_cap")), abs=1e-5)
    assert get(rows[0], "train/rate_cap") == 0.0  # nothing seen before the first epoch: nothing dropped


def test_rate_cap_on_the_selection_memory(tiny_demo, tmp_path):
    # with select_memory the cap is fitted on the memory's running means; epoch 1 starts with an empty memory, so its
    # cap and rate are 0, yet the memory reads every batch (or the cap could never lift)
    from yolov5_coteach.schedule import forget_rate

    t = run(tmp_path, tiny_demo, "--epochs", "2", "--name", "capmem", "--select-memory", "1")  # the cap by default
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))
    get = lambda r, k: float(next(v for c, v in r.items() if c.strip() == k))  # noqa: E731
    assert get(rows[0], "train/rate") == get(rows[0], "train/rate_cap") == get(rows[0], "train/separation") == 0.0
    assert get(rows[1], "train/separation") > 0.0  # a mixture was fitted on what epoch 1 read
    assert get(rows[1], "train/rate") == pytest.approx(min(forget_rate(2, 0.3, 1), get(rows[1], "train/rate_cap")),
                                                       abs=1e-5)
    mem = torch.load(t.save_dir / "weights" / "last.pt", weights_only=False)["select_memory"]
    assert all((mem[s]["count"] >= 1).float().mean() > 0.5 for s in ("f", "g"))


@pytest.mark.parametrize("cfg,balance", [("yolov5n.yaml", "class"), ("yolov5n-anchor.yaml", "median")])
def test_class_balance_and_mining_train(tiny_demo, tmp_path, cfg, balance):
    # a near-zero mining confidence makes the random models agree somewhere: mined boxes flow through assignment,
    # class-balanced selection (a quota per class on one head, class-median centring on the other) and the loss of
    # both heads for a whole epoch without breaking anything
    t = run(tmp_path, tiny_demo, "--epochs", "1", "--name", "mine", "--cfg", cfg, "--select-balance", balance,
            "--mine-conf", "0.001")
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))
    get = lambda r, k: float(next(v for c, v in r.items() if c.strip() == k))  # noqa: E731
    assert get(rows[0], "train/rate") > 0 and get(rows[0], "train/mined") > 0
    assert np.isfinite(get(rows[0], "train/box_loss"))
    assert (t.save_dir / "review.csv").is_file()


def test_noisy_label_gains_opt_in(tiny_demo, tmp_path):
    """Anchor-free head: Ultralytics' box 7.5 / dfl 1.5 by default; ``box_gains: noisy`` (the CLI's ``--box-gains
    noisy``) gives box 3.0 / dfl 3.0, plain training included (issue 12); each gain the user gives wins on its own.
    (The anchor head keeps the paper's 0.05: test_anchor_autoanchor_same_anchors_everywhere_and_not_on_resume.)"""
    base = {"model": "yolov5n.yaml", "data": str(tiny_demo), "project": str(tmp_path), "name": "g", "exist_ok": True,
            "device": "cpu", "imgsz": 64}
    gains = lambda **kw: (lambda a: (a.box, a.dfl))(CoTeachTrainer(overrides={**base, **kw}).args)  # noqa: E731
    assert gains() == gains(box_gains="ultralytics") == (7.5, 1.5)
    assert gains(coteach_mode="none", box_gains="noisy") == gains(box_gains="noisy") == (3.0, 3.0)
    assert gains(box=5.0, box_gains="noisy") == (5.0, 3.0) and gains(dfl=2.0, box_gains="noisy") == (3.0, 2.0)
    cli = resolve_overrides(get_args_parser().parse_args(["--data", str(tiny_demo), "--box-gains", "noisy"]))
    assert cli["box_gains"] == "noisy"
    with pytest.raises(ValueError, match="box_gains"):
        CoTeachTrainer(overrides={**base, "box_gains": "strong"})


def test_training_never_opens_the_noise_record_or_the_clean_labels(tiny_demo, tmp_path):
    """Issue 12's honesty check: with every option that judges labels on (mining, box correction by agreement, class
    correction, missed-object ignoring, the selection memory, the per-class forget rates, the review queue, label
    refinement, after the run and within it), a run opens neither the injector's noise.json nor anything
    under clean/ (they sit beside the train images, for the probe only; the probe is off here: noise_log none)."""
    import os
    import sys

    root = (tiny_demo.parent / "demo").resolve()
    secret = [str(root / "noise.json"), str(root / "clean")]
    assert (root / "noise.json").is_file() and any((root / "clean" / "labels" / "train").glob("*.txt"))
    seen, active = [], [True]

    def hook(event, args):  # audit hooks cannot be removed: this one goes quiet when the test ends
        if active[0] and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
            p = os.path.abspath(os.fsdecode(args[0]))
            if any(p == s or p.startswith(s + os.sep) for s in secret):
                seen.append(p)

    sys.addaudithook(hook)
    try:
        open(root / "noise.json").close()  # the hook sees a read of the record ...
        assert seen == [str(root / "noise.json")]
        seen.clear()
        t = run(tmp_path, tiny_demo, "--epochs", "2", "--name", "honest", "--box-correct", "1.0", "--correct-gate",
                "agree", "--class-correct", "0.5", "--missed-conf", "0.5", "--mine-conf", "0.3",
                "--select-memory", "1", "--rate-cap", "none", "--refine-rounds", "1", "--class-rates", "confidence",
                "--refine-every", "1",
                "--set", "noise_log=none")  # no cap: rate > 0
    finally:
        active[0] = False
    assert seen == []  # ... and training (both models, every option, validation, the review queue, the refined labels
    # and the second round trained on them) made none
    assert (t.save_dir / "review.csv").is_file() and float(t.model.rate) > 0  # the options were live
    assert t.model.criterion.class_scales is not None
    assert t.save_dir.name == "honest-refined1" and (tmp_path / "honest" / "refined" / "refine.json").is_file()
    assert (tmp_path / "honest" / "refine" / "review_e1.csv").is_file()  # the in-run refinement ran too


@pytest.mark.parametrize("cfg", ["yolov5n.yaml", "yolov5n-anchor.yaml"])
def test_frozen_judges_taken_at_full_rate_kept_out_of_training_and_resumed(tiny_demo, tmp_path, cfg):
    # agree-frozen: the judges are copies of both EMA models taken when r_e reaches r̂ (epoch 1 here, T_k 1); they
    # are no parameters of the pair, never change while the pair trains, and only last.pt carries them (for resume)
    args = get_args_parser().parse_args(["--data", str(tiny_demo), "--project", str(tmp_path), *COMMON,
                                         "--epochs", "3", "--name", "j", "--cfg", cfg, "--box-correct", "1.0",
                                         "--correct-gate", "agree-frozen", "--set", "agree_floor=0.0"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    seen = {}

    def first_batch(tr):
        pair = tr.model
        if "j" not in seen and pair.judges is not None:
            seen["j"] = [{k: v.clone() for k, v in j.state_dict().items()} for j in pair.judges]
            ema = tr.ema.ema
            seen["ema_equal"] = all(torch.equal(a.float(), b.float()) for m, j in zip((ema.model_f, ema.model_g),
                                    pair.judges) for a, b in zip(m.state_dict().values(), j.state_dict().values())
                                    if a.is_floating_point())
            seen["params"] = {id(p) for p in pair.parameters()}

    def interrupt(tr):
        if tr.epoch == 1:
            raise KeyboardInterrupt  # after the second epoch's checkpoint

    t.add_callback("on_train_batch_start", first_batch)
    t.add_callback("on_model_save", interrupt)
    with pytest.raises(KeyboardInterrupt):
        t.train()
    pair = t.model
    assert seen["ema_equal"]  # taken from the EMA models, at the first epoch at full rate
    assert all(not j.training for j in pair.judges)
    assert not any(id(p) in seen["params"] for j in pair.judges for p in j.parameters())
    assert not any(k.startswith("judges") for k in pair.state_dict())
    for j, before in zip(pair.judges, seen["j"]):  # a whole epoch of training later, unchanged
        assert all(torch.equal(v, before[k]) for k, v in j.state_dict().items())
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))
    moved = [float(next(v for c, v in r.items() if c.strip() == "train/moved")) for r in rows]
    assert all(0.0 <= m <= 1.0 for m in moved)
    w = t.save_dir / "weights"
    ck = torch.load(w / "last.pt", weights_only=False)
    assert ck["judges"] is not None and "judges" not in torch.load(w / "best.pt", weights_only=False)
    t2 = CoTeachTrainer(overrides={"resume": str(w / "last.pt")})
    got = {}
    t2.add_callback("on_train_batch_start", lambda tr: got.setdefault("j", tr.model.judges))
    t2.add_callback("on_train_batch_start", lambda tr: got.setdefault("ema", tr.ema.ema.model_f.state_dict()))
    t2.add_callback("on_train_batch_start", lambda tr: setattr(tr, "stop", True))
    t2.train()
    for j, before in zip(got["j"], seen["j"]):  # restored from last.pt, not re-taken from the resumed EMA
        assert all(torch.allclose(v.float(), before[k].float(), atol=1e-2) for k, v in j.state_dict().items()
                   if v.is_floating_point())
    assert not all(torch.allclose(v.float(), got["ema"][k].float(), atol=1e-2)
                   for k, v in got["j"][0].state_dict().items() if v.is_floating_point())


@pytest.mark.parametrize("cfg", ["yolov5n.yaml", "yolov5n-anchor.yaml"])
def test_judged_selection_takes_judges_at_judge_epoch_and_the_review_ranks_with_them(tiny_demo, tmp_path, cfg):
    import pandas as pd

    args = get_args_parser().parse_args(["--data", str(tiny_demo), "--project", str(tmp_path), *COMMON,
                                         "--epochs", "2", "--name", "sj", "--cfg", cfg, "--select-judges", "max",
                                         "--judge-epoch", "2"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    taken = {}
    t.add_callback("on_train_batch_start", lambda tr: taken.setdefault(tr.epoch, tr.model.judges is not None))
    t.train()
    assert taken == {0: False, 1: True}  # at full rate from epoch 1 (T_k 1), but judges only from epoch 2
    r = pd.read_csv(t.save_dir / "review.csv")
    lab = r[r.kind == "label"]
    assert lab.judge_f.notna().any() and lab.judge_g.notna().any()
    scored = lab.score_f.notna()
    assert 0 < lab.dropped_f[scored].mean() < 0.6  # about r̂ = 0.3 of the scored boxes, on the judged ranking


def test_mined_pool_pass_adds_what_both_find_in_a_row_and_forgets_it(coteach_run, monkeypatch):
    """``refresh_mined_pool`` on a trained pair whose detections are replaced by one fixed box per image: the box
    joins every image it does not overlap a label of after ``mine_pool`` passes, in original-image coordinates
    (the pass sees letterboxed, padded inputs), and leaves after a pass without it."""
    from yolov5_coteach.compat import unwrap_model, xywh2xyxy
    from yolov5_coteach.trainer import refresh_mined_pool

    t = coteach_run
    crit = unwrap_model(t.model).criterion
    nc = len(t.data["names"])
    box = torch.tensor([0.3, 0.3, 0.5, 0.5])  # normalised xyxy of the network input
    seen = {"on": True}

    def fixed(d):
        out = torch.zeros(d.pred_scores.shape[0], 1, 4 + nc)
        if seen["on"]:
            out[:, 0, :4], out[:, 0, 4 + 2] = box, 0.9  # class 2 at 0.9 for both models, every image
        return out

    monkeypatch.setattr(crit.loss_f, "detections", fixed)
    monkeypatch.setattr(t.coteach, "mine_pool", 2)
    ds = t.train_loader.dataset
    monkeypatch.setattr(ds, "mined_pool", {}, raising=False)
    for k in ("_pool_loader", "_pool", "pooled"):
        monkeypatch.setattr(t, k, None, raising=False)
    assert refresh_mined_pool(t) == 0 and ds.mined_pool == {}  # one pass: candidates only
    b = next(iter(t._pool_loader))  # the letterbox geometry, by hand: original = (input pixels - pad) / ratio
    (h, w), (oh, ow), ((r, _), (pw, ph)) = b["img"].shape[2:], b["ori_shape"][0], b["ratio_pad"][0]
    px = box * torch.tensor([w, h, w, h]) - torch.tensor([pw, ph, pw, ph])
    orig = px / r / torch.tensor([ow, oh, ow, oh])  # normalised xyxy of the original image
    free = []  # images where no label overlaps it (IoU < 0.3): the only ones it may join
    for lb in ds.labels:
        labels = xywh2xyxy(torch.as_tensor(lb["bboxes"]).view(-1, 4))
        if not len(labels) or float(torchvision.ops.box_iou(orig[None], labels).max()) < 0.3:
            free.append(lb["im_file"])
    assert 0 < len(free) < len(ds.labels)  # the case has both kinds
    assert refresh_mined_pool(t) == len(free)
    assert sorted(ds.mined_pool) == sorted(free)
    want = [2.0, *((orig[:2] + orig[2:]) / 2).tolist(), *(orig[2:] - orig[:2]).tolist()]  # class, cx cy w h
    for rows in ds.mined_pool.values():
        assert np.allclose(rows, [want], atol=1e-4)
    seen["on"] = False
    assert refresh_mined_pool(t) == 0 and ds.mined_pool == {}


def train_until_first_save(t, plant):
    """Train ``t`` with ``plant`` called at the end of its first epoch, and stop it at its first save, as an
    interruption would (its ``last.pt`` written)."""
    def interrupt(tr):
        raise KeyboardInterrupt

    t.add_callback("on_train_epoch_end", plant)
    t.add_callback("on_model_save", interrupt)
    with pytest.raises(KeyboardInterrupt):
        t.train()


def test_mined_pool_streaks_survive_resume(tiny_demo, tmp_path):
    """``last.pt`` (only it) carries each image's pool candidates and streaks, and a resumed run starts from them."""
    args = get_args_parser().parse_args(["--data", str(tiny_demo), "--project", str(tmp_path), *COMMON,
                                         "--epochs", "3", "--name", "pr", "--mine-pool", "2"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    cand = torch.tensor([[1.0, 0.1, 0.2, 0.3, 0.4, 1.0]])  # class, original xyxy, streak 1: one more pass to join

    def plant(tr):
        tr._pool = {tr.train_loader.dataset.im_files[0]: cand.clone()}

    train_until_first_save(t, plant)
    w = t.save_dir / "weights"
    ck = torch.load(w / "last.pt", weights_only=False)
    assert list(ck["mined_pool"]) == [t.train_loader.dataset.im_files[0]]
    assert torch.equal(ck["mined_pool"][t.train_loader.dataset.im_files[0]], cand)
    for f in ("best.pt", "last_g.pt"):  # the shipped models carry no training state
        assert "mined_pool" not in torch.load(w / f, weights_only=False), f
    t2 = CoTeachTrainer(overrides={"resume": str(w / "last.pt")})
    seen = {}
    t2.add_callback("on_train_start", lambda tr: seen.update(pool={k: v.clone() for k, v in tr._pool.items()}))
    t2.add_callback("on_train_start", lambda tr: setattr(tr, "stop", True))
    t2.train()
    assert list(seen["pool"]) == list(ck["mined_pool"]) and torch.equal(next(iter(seen["pool"].values())), cand)


def test_mine_pool_trains_with_workers_and_logs_its_columns(tiny_demo, tmp_path):
    """The pass runs at every epoch start once the rate is on, restarts the loader's workers, and its count and the
    probe's pool readings reach ``results.csv``."""
    t = run(tmp_path, tiny_demo, "--epochs", "3", "--name", "pool", "--mine-pool", "1", "--workers", "2")
    assert t._pool_loader is not None and isinstance(t.train_loader.dataset.mined_pool, dict)
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))
    assert len(rows) == 3
    for k in ("train/pooled", "noise/pool_boxes", "noise/pool_precision", "noise/pool_recall"):
        assert k in rows[0], k
    assert int(float(rows[-1]["train/pooled"])) == t.pooled == sum(len(v) for v in t.train_loader.dataset.mined_pool.values())


@pytest.mark.parametrize("cfg", ["yolov5n.yaml", "yolov5n-anchor.yaml"])
def test_mutual_learning_trains_both_heads(tiny_demo, tmp_path, cfg):
    """``--mutual``: a real pair of either head trains with the peer term on (forget rate > 0 from epoch 1)."""
    t = run(tmp_path, tiny_demo, "--epochs", "1", "--name", "mutual", "--cfg", cfg, "--mutual", "1")
    assert float(t.model.rate) > 0 and np.isfinite(float(t.loss))
    assert yaml.safe_load((t.save_dir / "coteach.yaml").read_text())["mutual"] == 1.0
    assert t.best.is_file() and t.best_g.is_file()


def test_size_strata_edges_come_from_the_train_labels(tiny_demo, tmp_path):
    """``--size-strata``: the trainer cuts the train labels into equal-count size strata once, and the pair's
    criterion ranks with those edges for a whole epoch."""
    from yolov5_coteach.selection import size_edges

    t = run(tmp_path, tiny_demo, "--epochs", "1", "--name", "strata", "--size-strata", "3")
    wh = np.concatenate([np.asarray(lb["bboxes"], np.float32).reshape(-1, 4)[:, 2:4]
                         for lb in t.train_loader.dataset.labels])
    expected = size_edges(torch.from_numpy(wh), 3)
    assert len(expected) == 2 and expected[0] < expected[1]
    assert torch.equal(t.model.size_edges, expected) and torch.equal(t.model.criterion.size_edges, expected)
    assert float(t.model.rate) > 0 and np.isfinite(float(t.loss))
    assert yaml.safe_load((t.save_dir / "coteach.yaml").read_text())["size_strata"] == 3
    rows = list(csv.DictReader(open(t.save_dir / "results.csv")))  # the noise probe ranked on the same groups
    assert any(c.strip().startswith("noise/") for c in rows[0])
    assert (t.save_dir / "review.csv").is_file()  # ... and so did the review


@pytest.mark.parametrize("cfg", ["yolov5n.yaml", "yolov5n-anchor.yaml"])
def test_class_rates_read_every_epoch_and_survive_resume(tiny_demo, tmp_path, cfg):
    """``--class-rates confidence``: either head's pair reads its confidence per labelled class through an epoch;
    only ``last.pt`` carries the readings, and a resumed run's next epoch takes its scales from them."""
    from yolov5_coteach.class_rates import BINS, detectability_scales

    args = get_args_parser().parse_args(["--data", str(tiny_demo), "--project", str(tmp_path), *COMMON, "--cfg", cfg,
                                         "--epochs", "2", "--name", "cr", "--class-rates", "confidence"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    seen = {}

    def plant(tr):  # the epoch's own readings, then ones a trained pair would give (class 1 read at a quarter)
        crit = tr.model.criterion
        seen["read"] = float(crit.class_hist.sum())
        crit.class_hist.zero_()
        crit.class_hist[0, 80], crit.class_hist[1, 20] = 30, 30

    train_until_first_save(t, plant)
    n_labels = sum(len(lb["cls"]) for lb in t.train_loader.dataset.labels)
    assert 0 < seen["read"] <= 2 * n_labels  # at most one reading per labelled box and side in an epoch
    w = t.save_dir / "weights"
    readings = torch.load(w / "last.pt", weights_only=False)["class_readings"]
    assert readings.shape == (t.data["nc"], BINS) and readings[0, 80] == 30 and readings[1, 20] == 30
    for f in ("best.pt", "last_g.pt"):
        assert "class_readings" not in torch.load(w / f, weights_only=False), f
    t2 = CoTeachTrainer(overrides={"resume": str(w / "last.pt")})
    t2.train()
    assert t2.class_scales == detectability_scales(readings).tolist()
    assert [round(v, 3) for v in t2.class_scales[:2]] == [1.0, 0.255]  # 0.205 / 0.805, the bins' middles
    rows = list(csv.DictReader(open(t2.save_dir / "results.csv")))
    assert [float(rows[-1][f"train/share{i}"]) for i in range(t.data["nc"])] == [round(v, 4) for v in t2.class_scales]
