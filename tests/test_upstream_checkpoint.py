"""Original YOLOv5 release checkpoints load as starting weights.

Test data provenance: no release file can be downloaded here, so the checkpoint is a stand-in written in the test:
this project's port of the network (the same module tree as ultralytics/yolov5 models/common.py and models/yolo.py
at commit 5081342: Conv(conv, bn, act), C3(cv1, cv2, cv3, m), Bottleneck(cv1, cv2), SPPF(cv1, cv2, m), Concat,
Detect(m, buffer ``anchors`` in grid units)), with every class re-labelled to upstream's module path
(``models.common.Conv``, ``models.yolo.Detect``, ``models.yolo.DetectionModel``), upstream's yaml format
(``depth_multiple``/``width_multiple``, ``Detect [nc, anchors]``), a half-precision ``model`` and ``ema``, pickled by
``torch.save`` as upstream's train.py does. The classes are removed from ``sys.modules`` before loading, as on a user's
machine without the yolov5 repository.
"""

import sys
import types
from copy import deepcopy

import pytest
import torch
from torch import nn

from yolov5_coteach.anchor import AnchorDetectionModel
from yolov5_coteach.anchor.upstream import is_upstream_checkpoint, load_upstream_checkpoint

UPSTREAM_CLASSES = {"Conv": "models.common", "C3": "models.common", "Bottleneck": "models.common",
                    "SPPF": "models.common", "Concat": "models.common", "AnchorDetect": "models.yolo",
                    "AnchorDetectionModel": "models.yolo"}
RENAME = {"AnchorDetect": "Detect", "AnchorDetectionModel": "DetectionModel"}


def _upstream_yaml(ours: dict) -> dict:
    d = {"nc": ours["nc"], "depth_multiple": 0.33, "width_multiple": 0.25, "anchors": ours["anchors"],
         "backbone": deepcopy(ours["backbone"]), "head": deepcopy(ours["head"])}
    d["head"][-1] = [[17, 20, 23], 1, "Detect", ["nc", "anchors"]]
    return d


@pytest.fixture
def upstream_pt(tmp_path, monkeypatch):
    torch.manual_seed(0)
    ref = AnchorDetectionModel("yolov5n-anchor.yaml", nc=5, verbose=False).eval()
    stand_in = deepcopy(ref)
    mods = {n: types.ModuleType(n) for n in ("models", "models.common", "models.yolo")}
    classes = {}
    for ours, mod in UPSTREAM_CLASSES.items():
        name = RENAME.get(ours, ours)
        classes[ours] = type(name, (nn.Module,), {"__module__": mod})
        setattr(mods[mod], name, classes[ours])
    for m in stand_in.modules():
        if type(m).__name__ in classes:
            m.__class__ = classes[type(m).__name__]
    head = stand_in.model[-1]
    head._buffers["anchors"] = head._buffers.pop("anchor_wh")
    stand_in.yaml = _upstream_yaml(ref.yaml)
    stand_in.names = [f"c{i}" for i in range(5)]
    for n, m in mods.items():
        monkeypatch.setitem(sys.modules, n, m)
    p = tmp_path / "yolov5n.pt"
    torch.save({"epoch": -1, "best_fitness": None, "model": deepcopy(stand_in).half(), "ema": None,
                "optimizer": None, "opt": {"cfg": "yolov5n.yaml"}}, p)
    for n in mods:
        monkeypatch.delitem(sys.modules, n)
    assert "models" not in sys.modules
    return p, ref


def test_release_checkpoint_loads_with_upstream_names(upstream_pt):
    p, ref = upstream_pt
    assert is_upstream_checkpoint(p)
    m = load_upstream_checkpoint(p).eval()
    assert type(m.model[-1]).__name__ == "AnchorDetect" and m.names == {i: f"c{i}" for i in range(5)}
    ref_sd, sd = ref.state_dict(), m.state_dict()
    assert sd.keys() == ref_sd.keys()
    for k in ref_sd:  # the weights went through fp16, as in a release file
        want = ref_sd[k].half().float() if ref_sd[k].is_floating_point() else ref_sd[k]
        assert torch.equal(sd[k], want), k
    x = torch.rand(1, 3, 64, 64)
    assert torch.allclose(m(x)[0], ref.half().float()(x)[0], atol=1e-4)


def test_not_an_upstream_checkpoint(tmp_path):
    p = tmp_path / "x.pt"
    torch.save({"model": None}, p)
    assert not is_upstream_checkpoint(p) and not is_upstream_checkpoint(tmp_path / "missing.pt")


@pytest.mark.slow
def test_release_checkpoint_as_weights_for_both_models(upstream_pt, tiny_demo, tmp_path):
    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.trainer import CoTeachTrainer

    p, ref = upstream_pt
    args = get_args_parser().parse_args([
        "--data", str(tiny_demo), "--weights", str(p), "--epochs", "1", "--imgsz", "64", "--batch-size", "8",
        "--device", "cpu", "--workers", "0", "--no-plots", "--project", str(tmp_path), "--name", "up",
        "--noise-rate", "0.3", "--ramp-epochs", "1"])
    t = CoTeachTrainer(overrides=resolve_overrides(args))
    start = {}
    t.add_callback("on_pretrain_routine_end", lambda tr: start.update(
        f=tr.model.model_f.state_dict()["model.0.conv.weight"].clone(),
        head=tr.model.model_f.model[-1].m[0].weight.shape))
    t.train()
    # the backbone starts from the release weights; nc 3 of the data != 5 of the file, so the head convs are new
    assert torch.allclose(start["f"], ref.state_dict()["model.0.conv.weight"].half().float())
    assert start["head"][0] == 3 * (5 + 3)
    assert type(t.model.model_f).__name__ == "AnchorDetectionModel" and t.args.box == 0.05
    assert t.best.is_file() and t.best_g.is_file()
