import pytest

from yolov5_coteach.config import CoTeachConfig, split_overrides


def test_defaults_are_the_papers():
    c = CoTeachConfig()
    assert (c.mode, c.select_loss, c.noise_rate, c.ramp_epochs) == ("per-object", "box+cls", 0.2, 150)
    assert (c.sel_box, c.sel_cls, c.sel_obj) == (0.05, 0.3, 0.7)
    assert c.terms == ("box", "cls")


@pytest.mark.parametrize(
    "kw, key",
    [
        ({"mode": "per-batch"}, "mode"),
        ({"select": "image"}, "select"),
        ({"select_loss": "box+iou"}, "select_loss"),
        ({"noise_rate": 1.2}, "noise_rate"),
        ({"ramp_epochs": -3}, "ramp_epochs"),
        ({"sel_cls": -1}, "sel_cls"),
    ],
)
def test_bad_values_name_the_key(kw, key):
    with pytest.raises(ValueError, match=key):
        CoTeachConfig(**kw)


def test_unknown_key_rejected_by_name():
    with pytest.raises(ValueError, match="forget_rte"):
        CoTeachConfig.from_dict({"forget_rte": 0.1})


def test_split_overrides_keeps_ultralytics_keys_clean():
    ul, ct = split_overrides({"epochs": 3, "lr0": 0.01, "noise_rate": 0.3, "mode": "none"})
    assert ul == {"epochs": 3, "lr0": 0.01} and ct == {"noise_rate": 0.3, "mode": "none"}


def test_cli_resolves_hyp_flags_and_resume():
    from yolov5_coteach.cli import get_args_parser, resolve_overrides

    ov = resolve_overrides(get_args_parser().parse_args(["--data", "d.yaml", "--epochs", "40", "--noise-rate", "0.3",
                                                         "--weights", "a.pt", "b.pt", "--set", "lr0=0.005"]))
    assert ov["model"] == "a.pt" and ov["weights_g"] == "b.pt" and ov["pretrained"] is True
    assert ov["ramp_epochs"] == 20 and ov["noise_rate"] == 0.3 and ov["lr0"] == 0.005 and ov["epochs"] == 40
    assert ov["mode"] == "per-object" and ov["select"] == "object"  # from hyp/hyp.coteach.yaml
    assert resolve_overrides(get_args_parser().parse_args(["--resume", "last.pt", "--device", "cpu"])) == {
        "resume": "last.pt", "device": "cpu"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        resolve_overrides(get_args_parser().parse_args(["--data", "d.yaml", "--set", "lr0"]))
