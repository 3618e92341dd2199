"""benchmarks/noisy_demo.py: a cached run is reused only while its settings are what its flags mean today."""

import argparse
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import noisy_demo  # noqa: E402

from yolov5_coteach.cli import get_args_parser, resolve_overrides  # noqa: E402
from yolov5_coteach.config import CoTeachConfig, split_overrides  # noqa: E402


def _flags(name: str, *extra: str) -> list[str]:
    return ["--data", "data/demo.yaml", *noisy_demo.RUNS[name], "--cfg", "yolov5n.yaml", "--epochs", "25", *extra]


def _finished(out: Path, flags: list[str], **changed) -> Path:
    """A finished run's folder whose ``coteach.yaml`` is what ``flags`` resolve to, with ``changed`` keys edited."""
    ct = split_overrides(resolve_overrides(get_args_parser().parse_args(flags)))[1]
    saved = {**CoTeachConfig.from_dict(ct).resolve_ramp(25).to_dict(), **changed}
    out.mkdir(parents=True)
    (out / "coteach.yaml").write_text(yaml.safe_dump(saved))
    (out / "metrics.json").write_text('{"f": {"metrics/mAP50-95(B)": 0.5}}')
    return out


def test_stale_keys_names_what_changed(tmp_path):
    flags = _flags("defaults")
    assert noisy_demo.stale_keys(_finished(tmp_path / "a", flags), flags, 25) == []
    # a run of the defaults from before class correction was one: another method under the same name
    old = _finished(tmp_path / "b", flags, class_correct=0.0, class_conf=0.3)
    assert noisy_demo.stale_keys(old, flags, 25) == ["class_correct", "class_conf"]
    # the same flags with that option pinned off are that old run
    assert noisy_demo.stale_keys(old, [*flags, "--class-correct", "0", "--class-conf", "0.3"], 25) == []
    assert noisy_demo.stale_keys(old, flags, 50) == ["ramp_epochs", "class_correct", "class_conf"]
    # plain training reads none of the selection's or the corrections' keys: a change of those does not touch it
    base = _flags("noisy")
    assert noisy_demo.stale_keys(_finished(tmp_path / "c", base, class_correct=0.0, select_balance="none"), base,
                                 25) == []
    assert noisy_demo.stale_keys(_finished(tmp_path / "d", base, box_gains="noisy"), base, 25) == ["box_gains"]
    # the paper's rows pin class correction off: its gate's default moving from 0.3 to 0.5 changes nothing there
    paper = _flags("per-object/object")
    assert noisy_demo.stale_keys(_finished(tmp_path / "f", paper, class_conf=0.3), paper, 25) == []
    assert noisy_demo.stale_keys(_finished(tmp_path / "g", flags, class_conf=0.3), flags, 25) == ["class_conf"]
    # a run from before a key existed is not stale for lacking it
    g = tmp_path / "g" / "coteach.yaml"
    g.write_text("\n".join(x for x in g.read_text().splitlines() if not x.startswith("class_conf")))
    assert noisy_demo.stale_keys(tmp_path / "g", flags, 25) == []
    (tmp_path / "e").mkdir()
    assert noisy_demo.stale_keys(tmp_path / "e", flags, 25) == ["coteach.yaml missing"]


def test_stale_keys_reads_a_run_from_before_extent_class_as_any(tmp_path):
    """The extent runs of sessions 30-31 predate ``extent_class`` and kept every confirmed extent (``any``); since its
    default is ``other`` they are another method under the same flags, while runs without extents are not touched."""
    ext = [*_flags("defaults"), "--extent-iou", "0.01", "--extent-conf", "0.001"]
    old = _finished(tmp_path / "a", ext)
    y = old / "coteach.yaml"
    y.write_text("\n".join(x for x in y.read_text().splitlines() if not x.startswith("extent_class")))
    assert noisy_demo.stale_keys(old, ext, 25) == ["extent_class"]
    assert noisy_demo.stale_keys(old, [*ext, "--extent-class", "any"], 25) == []
    flags = _flags("defaults")  # extents off in both: the key is gated, old runs stay the defaults' runs
    plain = _finished(tmp_path / "b", flags)
    y = plain / "coteach.yaml"
    y.write_text("\n".join(x for x in y.read_text().splitlines() if not x.startswith("extent_class")))
    assert noisy_demo.stale_keys(plain, flags, 25) == []


def test_a_stale_run_is_moved_aside_not_reused(tmp_path, monkeypatch):
    monkeypatch.setattr(noisy_demo, "ROOT", tmp_path)
    args = argparse.Namespace(cfg="yolov5n.yaml", profile="default", epochs=25, imgsz=128, batch=32, workers=2,
                              threads=1, tag="", extra=[], force=False, cached_only=True)
    out = tmp_path / "benchmarks" / "out" / "noisy_demo" / "defaults_e25_i128_s0"
    flags = ["--data", "data/demo.yaml", *noisy_demo.RUNS["defaults"], "--cfg", "yolov5n.yaml", "--imgsz", "128",
             "--epochs", "25", "--threads", "1"]
    _finished(out, flags)
    assert noisy_demo.run_one("defaults", 0, args)["f"]["metrics/mAP50-95(B)"] == 0.5  # the same settings: reused
    out.joinpath("coteach.yaml").write_text(out.joinpath("coteach.yaml").read_text().replace(
        "class_correct: 1.0", "class_correct: 0.0"))
    with pytest.raises(RuntimeError, match="other settings .class_correct"):  # a re-tabulation moves nothing
        noisy_demo.run_one("defaults", 0, args)
    assert (out / "metrics.json").exists()
    trained = []

    def fake_run(cmd, **kw):  # the training it would start: record its flags, fail fast
        trained.append(cmd)
        return subprocess.CompletedProcess(cmd, 1, "", "")

    monkeypatch.setattr(noisy_demo.subprocess, "run", fake_run)
    args.cached_only = False
    with pytest.raises(RuntimeError, match="failed"):
        noisy_demo.run_one("defaults", 0, args)
    aside = out.with_name(out.name + ".stale0")
    assert len(trained) == 1 and not (out / "metrics.json").exists()  # trained again, in a fresh folder
    assert yaml.safe_load((aside / "coteach.yaml").read_text())["class_correct"] == 0.0  # the old run kept beside
    assert (aside / "metrics.json").exists()


def test_environment_is_recorded_and_a_run_from_another_is_reported(tmp_path, monkeypatch, capsys):
    env = noisy_demo.environment()
    import torch

    assert env["torch"] == torch.__version__.split("+")[0] and env["machine"] and env["cpu"]
    monkeypatch.setattr(noisy_demo, "ROOT", tmp_path)
    args = argparse.Namespace(cfg="yolov5n.yaml", profile="default", epochs=25, imgsz=128, batch=32, workers=2,
                              threads=1, tag="", extra=[], force=False, cached_only=False)
    out = tmp_path / "benchmarks" / "out" / "noisy_demo" / "defaults_e25_i128_s0"
    summary = '@@{"f": {"metrics/mAP50(B)": 0.7, "metrics/mAP50-95(B)": 0.4}}'

    def fake_run(cmd, **kw):  # a training that finishes: the folder holds what a real one leaves for the cache
        flags = cmd[cmd.index("--data"):]
        ct = split_overrides(resolve_overrides(get_args_parser().parse_args(flags)))[1]
        out.mkdir(parents=True, exist_ok=True)
        (out / "coteach.yaml").write_text(yaml.safe_dump(CoTeachConfig.from_dict(ct).resolve_ramp(25).to_dict()))
        return subprocess.CompletedProcess(cmd, 0, summary, "")

    monkeypatch.setattr(noisy_demo.subprocess, "run", fake_run)
    assert noisy_demo.run_one("defaults", 0, args)["f"]["metrics/mAP50-95(B)"] == 0.4
    assert yaml.safe_load((out / "env.json").read_text()) == env  # written with the metrics
    capsys.readouterr()
    monkeypatch.setattr(noisy_demo.subprocess, "run", lambda *a, **k: pytest.fail("a cached run was retrained"))
    assert noisy_demo.run_one("defaults", 0, args)["f"]["metrics/mAP50-95(B)"] == 0.4
    assert "another environment" not in capsys.readouterr().out  # same machine: reused silently
    (out / "env.json").write_text(noisy_demo.json.dumps({**env, "torch": "0.0.1", "simd": "avx512f"}))
    assert noisy_demo.run_one("defaults", 0, args)["f"]["metrics/mAP50-95(B)"] == 0.4  # still reused
    said = capsys.readouterr().out
    assert "another environment" in said and "torch 0.0.1 -> " in said and "simd avx512f -> " in said
    (out / "env.json").unlink()  # a run from before the record: its environment is unknown
    noisy_demo.run_one("defaults", 0, args)
    assert "env.json missing" in capsys.readouterr().out


def test_a_refined_runs_last_epochs_are_its_last_rounds(tmp_path):
    """--refine-rounds: metrics.json sits in the first round's folder, but its numbers (best.pt and last5) are the
    last round's, read from that round's own results.csv; each round keeps its own."""
    import pandas as pd

    for name, f in (("r", [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]), ("r-refined1", [0.6, 0.7, 0.7, 0.8, 0.9, 1.0])):
        (tmp_path / name).mkdir()
        pd.DataFrame({"metrics/mAP50-95(B)": f, "metrics_g/mAP50-95(B)": [x / 2 for x in f]}).to_csv(
            tmp_path / name / "results.csv", index=False)
    m = {"f": {}, "g": {}, "run": "r-refined1", "rounds": [{"run": "r", "f": {}}, {"run": "r-refined1", "f": {}}]}
    m = noisy_demo.with_last_epochs(m, tmp_path / "r")
    assert m["f"]["last5"] == pytest.approx(0.82) and m["g"]["last5"] == pytest.approx(0.41)  # (0.7+0.7+0.8+0.9+1)/5
    assert m["rounds"][0]["f"]["last5"] == pytest.approx(0.4) and m["rounds"][1]["f"]["last5"] == pytest.approx(0.82)
    one = noisy_demo.with_last_epochs({"f": {}}, tmp_path / "r")  # one round: its own folder
    assert one["f"]["last5"] == pytest.approx(0.4)


def test_final_metrics_keeps_each_models_two_maps():
    s = {"f": {"metrics/mAP50(B)": 0.5, "metrics/mAP50-95(B)": 0.3, "fitness": 1}, "save_dir": "x"}
    assert noisy_demo.final_metrics(s) == {"f": {"metrics/mAP50(B)": 0.5, "metrics/mAP50-95(B)": 0.3}}


def test_a_refined_run_records_its_last_round_and_every_round(tmp_path, monkeypatch):
    monkeypatch.setattr(noisy_demo, "ROOT", tmp_path)
    args = argparse.Namespace(cfg="yolov5n.yaml", profile="default", epochs=25, imgsz=128, batch=32, workers=2,
                              threads=1, tag="rr1", extra=["--refine-rounds", "1"], force=False, cached_only=False)
    out = tmp_path / "benchmarks" / "out" / "noisy_demo" / "defaults_e25_i128_rr1_s0"
    rounds = [{"f": {"metrics/mAP50(B)": 0.6, "metrics/mAP50-95(B)": 0.3}, "save_dir": str(out)},
              {"f": {"metrics/mAP50(B)": 0.7, "metrics/mAP50-95(B)": 0.4}, "save_dir": f"{out}-refined1"}]
    said = "@@" + noisy_demo.json.dumps({**rounds[-1], "rounds": rounds})

    def fake_run(cmd, **kw):
        assert cmd[-2:] == ["--refine-rounds", "1"]
        out.mkdir(parents=True, exist_ok=True)
        return subprocess.CompletedProcess(cmd, 0, said, "")

    monkeypatch.setattr(noisy_demo.subprocess, "run", fake_run)
    noisy_demo.run_one("defaults", 0, args)
    m = noisy_demo.json.loads((out / "metrics.json").read_text())
    assert m["f"]["metrics/mAP50-95(B)"] == 0.4 and m["run"] == out.name + "-refined1"  # the last round's result
    assert [(r["run"], r["f"]["metrics/mAP50-95(B)"]) for r in m["rounds"]] == [(out.name, 0.3), (m["run"], 0.4)]


def test_the_pairs_control_drops_mines_and_refines_nothing_and_takes_no_extra(tmp_path, monkeypatch):
    ct = split_overrides(resolve_overrides(get_args_parser().parse_args(_flags("pair-plain"))))[1]
    cfg = CoTeachConfig.from_dict(ct).resolve_ramp(25)
    assert cfg.coteach_mode == "per-object" and cfg.noise_rate == 0.0 and cfg.refine_every is None
    monkeypatch.setattr(noisy_demo, "ROOT", tmp_path)
    (tmp_path / "benchmarks" / "out" / "noisy_demo").mkdir(parents=True)
    monkeypatch.setattr(noisy_demo, "profile_yaml", lambda profile, clean: f"{profile}-{'clean' if clean else 'noisy'}")
    trained = []

    def fake_run(cmd, **kw):
        trained.append(cmd)
        return subprocess.CompletedProcess(cmd, 1, "", "")

    monkeypatch.setattr(noisy_demo.subprocess, "run", fake_run)
    args = argparse.Namespace(cfg="yolov5n.yaml", profile="mix-b", epochs=25, imgsz=128, batch=32, workers=2,
                              threads=1, tag="opt", extra=["--mine-conf", "0.3"], force=False)
    for name in ("pair-plain", "clean-pair", "defaults"):
        with pytest.raises(RuntimeError, match="failed"):
            noisy_demo.run_one(name, 0, args)
    plain, clean, method = trained
    assert plain[plain.index("--data") + 1] == "mix-b-noisy" and clean[clean.index("--data") + 1] == "mix-b-clean"
    assert "--mine-conf" not in plain + clean and method[-2:] == ["--mine-conf", "0.3"]  # the option is the method's
    names = [c[c.index("--name") + 1] for c in trained]
    assert names == ["pair-plain_mix-b_e25_i128_s0", "clean-pair_e25_i128_s0", "defaults_mix-b_e25_i128_opt_s0"]


def test_paired_gap_is_measured_between_the_pairs_controls():
    # f+g 0.432 between the noisy control 0.418 and the clean control 0.488: (0.432 - 0.418) / 0.070 = 20 %
    assert noisy_demo.paired_gap(0.432, 0.418, 0.488, "f+g") == " +20% |"
    assert noisy_demo.paired_gap(0.410, 0.418, 0.488, "f+g") == " -11% |"
    assert noisy_demo.paired_gap(0.432, 0.418, 0.488, "f") == " |"  # a single model has no paired gap


def test_some_runs_hands_noisy_demo_its_settings(monkeypatch, capsys):
    import some_runs

    seen = []

    def fake_run_one(name, seed, args):
        seen.append((name, seed, args.profile, args.tag, args.extra, args.threads, args.workers, args.epochs))
        return {"f": {"metrics/mAP50-95(B)": 0.4, "last5": 0.3}, "g": {"metrics/mAP50-95(B)": 0.5, "last5": 0.4}}

    monkeypatch.setattr(noisy_demo, "run_one", fake_run_one)
    line = some_runs.run("miss-0.3:defaults:2:pu30:--miss-rate,0.3", 25)
    assert seen == [("defaults", 2, "miss-0.3", "pu30", ["--miss-rate", "0.3"], 1, 1, 25)]
    assert '"f+g": {"best": 0.45, "last5": 0.35}' in line
    some_runs.run("clean-labels:noisy:0", 25)  # no tag, no extra; the clean labels as a profile
    assert seen[-1][:5] == ("noisy", 0, "clean-labels", "", [])
    assert noisy_demo.PROFILES["clean-labels"] == noisy_demo._OFF
    with pytest.raises(SystemExit, match="unknown profile or run"):
        some_runs.run("miss-0.7:defaults:0", 25)
    # a bad spec anywhere in the list stops the command before the first run, not when its turn comes
    n = len(seen)
    monkeypatch.setattr(sys, "argv", ["some_runs.py", "miss-0.3:defaults:0", "mix:defaults:2"])
    with pytest.raises(SystemExit, match="'mix:defaults:2'"):
        some_runs.main()
    monkeypatch.setattr(sys, "argv", ["some_runs.py", "miss-0.3:defaults:x"])
    with pytest.raises(SystemExit, match="no integer"):
        some_runs.main()
    assert len(seen) == n
