import pytest

from yolov5_coteach.config import CoTeachConfig, split_overrides


def test_defaults_are_the_papers():
    c = CoTeachConfig()
    assert (c.coteach_mode, c.select_loss, c.noise_rate, c.ramp_epochs) == ("per-object", "box+cls", 0.2, None)
    assert CoTeachConfig().resolve_ramp(300).ramp_epochs == 150  # the paper: T_k 150 of 300 epochs
    assert CoTeachConfig().resolve_ramp(25).ramp_epochs == 12 and CoTeachConfig().resolve_ramp(1).ramp_epochs == 1
    assert CoTeachConfig(ramp_epochs=7).resolve_ramp(300).ramp_epochs == 7  # an explicit value is kept
    assert (c.sel_box, c.sel_cls, c.sel_obj) == (0.05, 0.3, 0.7)
    assert c.terms == ("box", "cls")


@pytest.mark.parametrize(
    "kw, key",
    [
        ({"coteach_mode": "per-batch"}, "coteach_mode"),
        ({"select": "image"}, "select"),
        ({"select_loss": "box+iou"}, "select_loss"),
        ({"noise_rate": 1.2}, "noise_rate"),
        ({"ramp_epochs": -3}, "ramp_epochs"),
        ({"sel_cls": -1}, "sel_cls"),
        ({"agree_floor": 1.0}, "agree_floor"),
        ({"correct_gate": "frozen"}, "correct_gate"),
        ({"select_judges": "min"}, "select_judges"),
        ({"judge_epoch": 0}, "judge_epoch"),
        ({"class_conf": 1.5}, "class_conf"),
        ({"class_correct": -0.1}, "class_correct"),
    ],
)
def test_bad_values_name_the_key(kw, key):
    with pytest.raises(ValueError, match=key):
        CoTeachConfig(**kw)


def test_unknown_key_rejected_by_name():
    with pytest.raises(ValueError, match="forget_rte"):
        CoTeachConfig.from_dict({"forget_rte": 0.1})


def test_split_overrides_keeps_ultralytics_keys_clean():
    ul, ct = split_overrides({"epochs": 3, "lr0": 0.01, "noise_rate": 0.3, "coteach_mode": "none"})
    assert ul == {"epochs": 3, "lr0": 0.01} and ct == {"noise_rate": 0.3, "coteach_mode": "none"}
    # Ultralytics' Model.train() adds mode="train": it is Ultralytics' key and stays theirs
    ul, ct = split_overrides({"mode": "train", "noise_rate": 0.3})
    assert ul == {"mode": "train"} and ct == {"noise_rate": 0.3}
    # a hyp file of an earlier release ('mode: none') still means ours
    assert split_overrides({"mode": "none"}) == ({}, {"coteach_mode": "none"})
    assert CoTeachConfig.from_dict({"mode": "per-image"}).coteach_mode == "per-image"  # an old checkpoint's settings


def test_no_coteach_key_collides_with_an_ultralytics_key():
    from ultralytics.utils import DEFAULT_CFG_KEYS

    assert not CoTeachConfig.keys() & set(DEFAULT_CFG_KEYS)


def test_cli_resolves_hyp_flags_and_resume(tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    ov = resolve_overrides(get_args_parser().parse_args(["--data", str(d), "--epochs", "40", "--noise-rate", "0.3",
                                                         "--weights", "a.pt", "b.pt", "--set", "lr0=0.005"]))
    assert ov["model"] == "a.pt" and ov["weights_g"] == "b.pt" and ov["pretrained"] is True
    assert ov["data"] == str(d) and "ramp_epochs" not in ov  # the trainer resolves the ramp (one default)
    assert ov["noise_rate"] == 0.3 and ov["lr0"] == 0.005 and ov["epochs"] == 40
    assert ov["coteach_mode"] == "per-object" and ov["select"] == "object"  # from hyp/hyp.coteach.yaml
    assert resolve_overrides(get_args_parser().parse_args(["--resume", "last.pt", "--device", "cpu"])) == {
        "resume": "last.pt", "device": "cpu"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        resolve_overrides(get_args_parser().parse_args(["--data", str(d), "--set", "lr0"]))


def test_cli_mining_default_on_and_off(tmp_path):
    """Mining is on by default (hyp and dataclass agree at 0.5); ``--mine-conf off`` beats the hyp's value and reaches
    the config as None (the paper), a number sets it, anything else is a clear error."""
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import split_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    assert resolve_overrides(parse(["--data", str(d)]))["mine_conf"] == CoTeachConfig().mine_conf == 0.5
    ov = resolve_overrides(parse(["--data", str(d), "--mine-conf", "off", "--missed-conf", "0.6"]))
    ct = CoTeachConfig(**split_overrides(ov)[1])
    assert ct.mine_conf is None and ct.missed_conf == 0.6
    assert resolve_overrides(parse(["--data", str(d), "--mine-conf", "0.7"]))["mine_conf"] == 0.7
    with pytest.raises(SystemExit):  # argparse's own error message names the flag
        parse(["--data", str(d), "--mine-conf", "high"])


@pytest.mark.parametrize("key", ["relabel_conf", "rebox_conf", "extent_iou"])
def test_dropped_box_rescue_flags_and_their_limits(tmp_path, key):
    """``--relabel-conf`` / ``--rebox-conf`` / ``--extent-iou`` are off by default, a number reaches the config, ``off`` is None; out of
    (0, 1) or with ``drop_terms: split`` (no whole-box verdict to undo) it is a clear error naming the key."""
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import split_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    flag = "--" + key.replace("_", "-")
    assert getattr(CoTeachConfig(), key) is None and key not in resolve_overrides(parse(["--data", str(d)]))
    ov = resolve_overrides(parse(["--data", str(d), flag, "0.6"]))
    assert getattr(CoTeachConfig(**split_overrides(ov)[1]), key) == 0.6
    assert resolve_overrides(parse(["--data", str(d), flag, "off"]))[key] is None
    for bad in ({key: 1.0}, {key: 0.0}, {key: 0.5, "drop_terms": "split"}):
        with pytest.raises(ValueError, match=key):
            CoTeachConfig(**bad)


def test_extent_conf_flag_and_its_limits(tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import split_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    assert CoTeachConfig().extent_conf == 0.5
    ov = resolve_overrides(parse(["--data", str(d), "--extent-iou", "0.7", "--extent-conf", "0.4"]))
    assert (CoTeachConfig(**split_overrides(ov)[1]).extent_iou, CoTeachConfig(**split_overrides(ov)[1]).extent_conf) == (
        0.7, 0.4)
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="extent_conf"):
            CoTeachConfig(extent_conf=bad)


def test_extent_class_flag_and_its_choices(tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import split_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    assert CoTeachConfig().extent_class == "other"  # session 32's default; "any" is sessions 30-31's behaviour
    ov = resolve_overrides(parse(["--data", str(d), "--extent-iou", "0.01", "--extent-class", "any"]))
    assert CoTeachConfig(**split_overrides(ov)[1]).extent_class == "any"
    with pytest.raises(SystemExit):
        parse(["--data", str(d), "--extent-class", "same"])
    with pytest.raises(ValueError, match="extent_class"):
        CoTeachConfig(extent_class="same")


def test_extent_memory_flag_and_what_it_needs(tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import split_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    assert CoTeachConfig().extent_memory is None  # off: this mini-batch's naming alone (session 32)
    ov = resolve_overrides(parse(["--data", str(d), "--extent-iou", "0.01", "--extent-memory", "0.9"]))
    assert CoTeachConfig(**split_overrides(ov)[1]).extent_memory == 0.9
    ov = resolve_overrides(parse(["--data", str(d), "--extent-iou", "0.01", "--extent-memory", "off"]))
    assert CoTeachConfig(**split_overrides(ov)[1]).extent_memory is None
    for bad in ({"extent_iou": 0.01, "extent_memory": 0.0}, {"extent_iou": 0.01, "extent_memory": 1.5}):
        with pytest.raises(ValueError, match="extent_memory"):
            CoTeachConfig(**bad)
    for bad in ({"extent_memory": 0.9}, {"extent_iou": 0.01, "extent_class": "any", "extent_memory": 0.9}):
        with pytest.raises(ValueError, match="extent_iou and extent_class: other"):
            CoTeachConfig(**bad)


def test_class_correction_flags_reach_the_config(tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    # on by default since session 22 (relabel at the 0.5 gate), in the dataclass and in the CLI's hyp alike
    assert (CoTeachConfig().class_correct, CoTeachConfig().class_conf) == (1.0, 0.5)
    ct = CoTeachConfig(**split_overrides(resolve_overrides(parse(["--data", str(d)])))[1])
    assert (ct.class_correct, ct.class_conf) == (1.0, 0.5)
    ov = resolve_overrides(parse(["--data", str(d), "--class-correct", "0.5", "--class-conf", "0.4"]))
    assert (CoTeachConfig(**split_overrides(ov)[1]).class_correct, CoTeachConfig(**split_overrides(ov)[1]).class_conf) \
        == (0.5, 0.4)
    ov = resolve_overrides(parse(["--data", str(d), "--class-correct", "0"]))  # the paper: off
    assert CoTeachConfig(**split_overrides(ov)[1]).class_correct == 0.0


def test_agree_floor_and_margin_default_to_the_gate_they_were_measured_with(tmp_path):
    """Unset, the frozen-judge gate takes floor 0.1 and margin 0.1 (the one setting it was measured with), the live
    gates and conf 0.0 and 0.2; a value given wins, and ``--correct-gate agree-frozen`` alone reaches (0.1, 0.1)."""
    from yolov5_coteach.cli import get_args_parser, resolve_overrides

    gate = lambda g, **kw: (lambda c: (c.agree_floor, c.agree_margin))(CoTeachConfig(correct_gate=g, **kw))  # noqa: E731
    assert gate("agree-frozen") == (0.1, 0.1)
    assert gate("agree") == gate("agree-median") == gate("conf") == (0.0, 0.2)
    assert gate("agree-frozen", agree_floor=0.0) == (0.0, 0.1) and gate("agree", agree_margin=0.3) == (0.0, 0.3)
    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    ov = resolve_overrides(get_args_parser().parse_args(["--data", str(d), "--box-correct", "1", "--correct-gate",
                                                         "agree-frozen"]))
    ct = CoTeachConfig(**split_overrides(ov)[1])
    assert (ct.agree_floor, ct.agree_margin) == (0.1, 0.1)
    # saved resolved: a run's coteach.yaml and checkpoint read back the same, whatever the defaults become
    assert CoTeachConfig.from_dict(ct.to_dict()).to_dict() == ct.to_dict() and ct.to_dict()["agree_floor"] == 0.1


def test_a_config_object_with_overrides_resolves_the_derived_keys_for_the_new_settings(tiny_demo, tmp_path):
    """``CoTeachTrainer(coteach=CoTeachConfig(...), overrides=...)``: the floor, margin and rate cap the object filled in
    for its own settings are not carried over, so an override of the gate (or of the memory) gets its own, as the CLI
    and dicts do; values the user gave are carried, and a derived value changed by hand counts as given."""
    from yolov5_coteach.trainer import CoTeachTrainer

    c = CoTeachConfig(box_correct=1.0)  # gate conf: floor 0.0, margin 0.2, rate cap none, all filled in
    assert (c.agree_floor, c.agree_margin, c.rate_cap) == (0.0, 0.2, "none")
    assert not {"agree_floor", "agree_margin", "rate_cap"} & set(c.given()) and c.given()["box_correct"] == 1.0
    moved = CoTeachConfig.from_dict({**c.given(), "correct_gate": "agree-frozen", "select_memory": 1.0})
    assert (moved.agree_floor, moved.agree_margin, moved.rate_cap) == (0.1, 0.1, "mixture")
    assert CoTeachConfig(agree_floor=0.0).given()["agree_floor"] == 0.0  # given: kept under any gate
    c.agree_margin = 0.3
    assert c.given()["agree_margin"] == 0.3 and "agree_floor" not in c.given()
    t = CoTeachTrainer(coteach=CoTeachConfig(box_correct=1.0, agree_floor=0.05), overrides=dict(
        model="yolov5n.yaml", data=str(tiny_demo), epochs=1, imgsz=64, device="cpu", workers=0, plots=False,
        project=str(tmp_path), name="run", correct_gate="agree-frozen"))
    assert (t.coteach.correct_gate, t.coteach.agree_floor, t.coteach.agree_margin) == ("agree-frozen", 0.05, 0.1)


def test_mine_pool_flag_and_its_limits(tmp_path):
    """``--mine-pool`` is off by default, an integer reaches the config, ``off`` is None; it needs ``mine_conf`` and
    a whole number of epochs >= 1, else a clear error naming the key."""
    from yolov5_coteach.cli import get_args_parser, resolve_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    assert CoTeachConfig().mine_pool is None and "mine_pool" not in resolve_overrides(parse(["--data", str(d)]))
    ov = resolve_overrides(parse(["--data", str(d), "--mine-pool", "3"]))
    assert CoTeachConfig(**split_overrides(ov)[1]).mine_pool == 3
    assert resolve_overrides(parse(["--data", str(d), "--mine-pool", "off"]))["mine_pool"] is None
    with pytest.raises(SystemExit):
        parse(["--data", str(d), "--mine-pool", "2.5"])
    for bad in ({"mine_pool": 0}, {"mine_pool": 1.5}, {"mine_pool": True}, {"mine_pool": 2, "mine_conf": None}):
        with pytest.raises(ValueError, match="mine_pool"):
            CoTeachConfig(**bad)


def test_mutual_flag_reaches_the_config_and_is_off_by_default(tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    assert CoTeachConfig(**split_overrides(resolve_overrides(parse(["--data", str(d)])))[1]).mutual == 0.0
    ov = resolve_overrides(parse(["--data", str(d), "--mutual", "0.5"]))
    assert CoTeachConfig(**split_overrides(ov)[1]).mutual == 0.5
    ov = resolve_overrides(parse(["--data", str(d), "--mutual", "1", "--mutual-where", "background"]))
    assert CoTeachConfig(**split_overrides(ov)[1]).mutual_where == "background"
    assert CoTeachConfig().mutual_where == "all"


def test_size_strata_flag_and_its_limits(tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import split_overrides

    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    parse = get_args_parser().parse_args
    assert CoTeachConfig().size_strata == 1 and "size_strata" not in resolve_overrides(parse(["--data", str(d)]))
    ov = resolve_overrides(parse(["--data", str(d), "--size-strata", "3"]))
    assert CoTeachConfig(**split_overrides(ov)[1]).size_strata == 3
    for bad in ({"size_strata": 0}, {"size_strata": 1.5}, {"size_strata": True},
                {"size_strata": 3, "select_balance": "none"}):  # no groups to cut
        with pytest.raises(ValueError, match="size_strata"):
            CoTeachConfig(**bad)


@pytest.mark.parametrize(
    "flags, says",
    [
        (["--miss-rate", "2"], "train-coteach: error: coteach key 'miss_rate' must be a number in [0, 0.9]"),
        (["--set", "select_loss=box+iou"], "train-coteach: error: coteach key 'select_loss' must be '+'-joined"),
        (["--set", "nois_rate=0.3"], "train-coteach: error: 'nois_rate' is neither an Ultralytics argument nor a "
                                     "co-teaching key (similar keys: noise_rate"),
        (["--set", "foo=1", "lr=0.1"], "train-coteach: error: 'foo' is neither an Ultralytics argument nor a "
                                                "co-teaching key; 'lr' is neither"),
        (["--set", "epochs=abc"], "train-coteach: error: 'epochs=abc' is of invalid type str"),
        (["--set", "fliplr=3"], "train-coteach: error: 'fliplr=3' is an invalid value"),
        (["--set", "novalue"], "train-coteach: error: --set expects KEY=VALUE, got 'novalue'"),
        (["--weights", "a.pt", "b.pt", "c.pt"], "train-coteach: error: --weights takes one or two .pt files, got 3"),
    ],
)
def test_cli_rejects_a_bad_setting_in_one_line_before_building_anything(tmp_path, monkeypatch, flags, says):
    """Every kind of bad setting (a co-teaching value, an unknown key, an Ultralytics value of the wrong type) ends
    the console script with one line naming it, and before a trainer is built (so before a model or a dataset)."""
    from yolov5_coteach import trainer as trainer_module
    from yolov5_coteach.cli import cli

    def built(*a, **k):
        raise AssertionError("a trainer was built before the settings were checked")

    monkeypatch.setattr(trainer_module.CoTeachTrainer, "__init__", built)
    d = tmp_path / "d.yaml"
    d.write_text("names: {0: a}\n")
    with pytest.raises(SystemExit) as e:
        cli(["--data", str(d), "--project", str(tmp_path), *flags])
    msg = str(e.value.code)
    assert msg.startswith(says) and "\n" not in msg and "Traceback" not in msg, msg


def test_settings_check_passes_good_settings_and_leaves_them_as_given(tmp_path):
    from yolov5_coteach.cli import check_settings

    ov = {"model": "yolov5n.yaml", "data": "demo.yaml", "epochs": 3, "hide_labels": True, "miss_rate": 0.15,
          "noise_rate": 0.2}
    before = dict(ov)
    check_settings(ov)  # a deprecated Ultralytics key is Ultralytics' to rename, not an error
    assert ov == before  # upstream renames deprecated keys in place: the check works on a copy
    check_settings({"resume": str(tmp_path / "last.pt"), "foo": 1})  # a resume's settings are the checkpoint's
