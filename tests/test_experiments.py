"""The experiment runner: table plans and the paper's numbers by hand, then the demo preset end to end (tiny)."""

import argparse

import pytest

from yolov5_coteach.experiments import Row, get_args_parser, main, summarise, table_rows, write_tables


def test_tables_follow_the_paper():
    main_rows = table_rows("main", "kitti")
    assert [r.name for r in main_rows] == ["OWLv2", "Base", "Soft distillation", "Data distillation",
                                          "Standard co-teaching", "Per-object co-teaching",
                                          "Base (package defaults)", "Per-object co-teaching (package defaults)",
                                          "Base (ground truth)"]
    by = {r.name: r for r in main_rows}
    assert by["Per-object co-teaching"].paper == (46.61, 22.05)
    assert by["Soft distillation"].flags == ["--mode", "soft", "--box-gains", "ultralytics", "--miss-rate", "0"]
    # the paper's rows rank as the paper does, mine nothing, move no class, refine no label and believe no object
    # missed, whatever the package's defaults
    paper = ["--select-balance", "none", "--mine-conf", "off", "--class-correct", "0", "--refine-every", "off",
             "--box-gains", "ultralytics", "--miss-rate", "0"]
    assert by["Per-object co-teaching"].flags == ["--mode", "per-object", *paper]
    assert by["Standard co-teaching"].flags == ["--mode", "per-image", *paper]
    assert by["Per-object co-teaching (package defaults)"].paper is None  # beyond the paper: no number to compare
    assert by["Data distillation"].labels == "tta" and by["Base (ground truth)"].labels == "gt"
    assert table_rows("main", "acdc")[0].paper == (18.82, 8.92) and table_rows("main")[0].paper is None
    lsel = table_rows("lsel", "kitti")
    assert len(lsel) == 7 and lsel[3].flags[-1] == "box+cls" and lsel[3].paper == 46.61
    gt = table_rows("gt-mix", "kitti")
    assert gt[-1].mix == (1.0, 0.25) and gt[-1].name == "75 % pseudo / 25 % GT" and gt[-1].paper == 77.80
    assert [r.mix[0] for r in table_rows("unlabelled")] == [0.6, 0.7, 0.8, 0.9, 1.0]
    with pytest.raises(ValueError, match="--table"):
        table_rows("nope")


def test_summary_and_table_by_hand(tmp_path):
    rows = [Row("Base", "pseudo", paper=(31.12, 16.18)), Row("OWLv2", "teacher", paper=(32.34, 16.52))]
    res = {("base", 0): {"f": {"metrics/mAP50(B)": 0.30, "metrics/mAP50-95(B)": 0.10}, "seconds": 60},
           ("base", 1): {"f": {"metrics/mAP50(B)": 0.40, "metrics/mAP50-95(B)": 0.20}, "seconds": 60},
           ("owlv2", 0): None}
    s = summarise(rows, res, [0, 1])
    assert s[0]["map50"] == pytest.approx(35.0) and s[0]["map50_spread"] == pytest.approx(5.0)
    assert s[0]["minutes"] == 2.0 and s[1]["runs"] == 0
    args = argparse.Namespace(paper="kitti", cfg="yolov5n.yaml", epochs=1, imgsz=64, seeds=[0, 1])
    write_tables(s, "main", args, tmp_path)
    md = (tmp_path / "table.md").read_text()
    assert "| Base | pseudo | 35.00 ± 5.00 | 15.00 ± 5.00 | 31.12 | 16.18 | 2.0 |" in md
    assert "| OWLv2 | teacher | not run (needs a real teacher) | – | 32.34 | 16.52 |" in md
    assert (tmp_path / "table.csv").read_text().splitlines()[0].startswith("row,labels,runs,paper")
    assert (tmp_path / "table.png").is_file()


@pytest.mark.slow
def test_demo_preset_end_to_end_and_resumes(tmp_path):
    args = get_args_parser().parse_args(
        ["--preset", "demo", "--out", str(tmp_path / "exp"), "--epochs", "1", "--imgsz", "64", "--workers", "0",
         "--rows", "Base", "Soft distillation", "Per-object co-teaching", "OWLv2",
         "--train-args", "--set", "fraction=0.1"])
    out = main(args)
    s = {r["row"]: r for r in out["summary"]}
    assert s["Base"]["runs"] == 1 and s["Per-object co-teaching"]["map50_g"] is not None
    assert s["OWLv2"]["runs"] == 0  # no teacher in the demo preset: listed, not run
    md = (tmp_path / "exp" / "table.md").read_text()
    assert "Soft distillation" in md and "not run" in md
    commands = (tmp_path / "exp" / "commands.sh").read_text().splitlines()
    assert len(commands) == 3 and all("--epochs 1" in c for c in commands)
    auto = list((tmp_path / "exp" / "labels" / "demo_auto" / "auto_labels" / "train").glob("*.npz"))
    assert len(auto) == 400  # the simulated teacher's auto labels of every demo train image
    main(args)  # resumed: every finished row is kept, nothing retrained
    assert (tmp_path / "exp" / "commands.sh").read_text().splitlines() == commands


@pytest.mark.slow
def test_teacher_path_labels_twice_and_fills_the_teacher_row(tmp_path, tiny_demo, tiny_owlv2):
    # the real path with a local (tiny, random) OWLv2: plain labels + the teacher's own val mAP, TTA labels for data
    # distillation, each row trained on its own labels
    args = get_args_parser().parse_args(
        ["--data", str(tiny_demo), "--teacher", str(tiny_owlv2), "--out", str(tmp_path / "exp"), "--epochs", "1",
         "--imgsz", "64", "--batch", "8", "--workers", "0", "--cfg", "yolov5n.yaml", "--paper", "kitti",
         "--rows", "OWLv2", "Data distillation", "--train-args", "--set", "fraction=0.5"])
    out = main(args)
    s = {r["row"]: r for r in out["summary"]}
    assert s["OWLv2"]["runs"] == 1 and s["Data distillation"]["runs"] == 1
    for kind in ("plain", "tta"):
        assert (tmp_path / "exp" / "labels" / kind / "data.yaml").is_file()
    assert (tmp_path / "exp" / "labels" / "plain" / "eval.json").is_file()
    cmds = (tmp_path / "exp" / "commands.sh").read_text()
    assert "--tta flip zoom" in cmds and "labels/tta/data.yaml" in cmds
    assert "| OWLv2 | teacher |" in (tmp_path / "exp" / "table.md").read_text()


def test_method_rows_resolve_through_the_cli(tmp_path):
    """The rows' flags, parsed as train_coteach.py parses them (with the built-in hyp), give the paper's method on the
    paper's rows (Ultralytics' loss gains on plain training too) and the package's defaults (class-median ranking, mining,
    the noisy-label gains) on the defaults rows."""
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import CoTeachConfig, split_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    by = {r.name: r for r in table_rows("main")}
    cfg = lambda row: CoTeachConfig(**split_overrides(resolve_overrides(get_args_parser().parse_args(  # noqa: E731
        ["--data", str(d), *by[row].flags])))[1])
    paper, ours = cfg("Per-object co-teaching"), cfg("Per-object co-teaching (package defaults)")
    assert (paper.coteach_mode, paper.select_balance, paper.mine_conf, paper.class_correct, paper.box_gains) == (
        "per-object", "none", None, 0.0, "ultralytics")
    assert (ours.coteach_mode, ours.select_balance, ours.mine_conf, ours.class_correct, ours.box_gains) == (
        "per-object", "median", 0.5, 1.0, "ultralytics")
    for row in ("Base", "Soft distillation", "Data distillation", "Base (ground truth)"):  # the paper's plain training
        assert cfg(row).box_gains == "ultralytics", row
    base = cfg("Base (package defaults)")
    assert base.coteach_mode == "none" and base.box_gains == "ultralytics"
    assert cfg("Standard co-teaching").coteach_mode == "per-image" and cfg("Standard co-teaching").mine_conf is None
    assert cfg("Standard co-teaching").class_correct == 0.0

