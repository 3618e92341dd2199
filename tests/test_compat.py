"""Every private Ultralytics symbol the plugin relies on imports from compat: an upgrade fails here first."""

import inspect

import pytest

from yolov5_coteach import compat


def test_private_symbols_import():
    for name in ("DEFAULT_CFG", "DEFAULT_CFG_DICT", "DEFAULT_CFG_KEYS", "BaseTrainer", "DetectionTrainer",
                 "DetectionValidator", "DetectionModel", "Ensemble", "load_checkpoint", "BboxLoss", "DFLoss", "E2ELoss",
                 "v8DetectionLoss", "bbox_iou", "bbox2dist", "make_anchors", "ModelEMA",
                 "convert_optimizer_state_dict_to_fp16", "unwrap_model", "get_cfg", "cfg2dict", "Detect",
                 "yaml_model_load", "YOLODataset", "build_yolo_dataset", "xywh2xyxy", "xyxy2xywh", "scale_boxes"):
        assert getattr(compat, name) is not None, name


def test_mirrored_upstream_methods_have_the_expected_shape():
    # the methods our overrides mirror must still exist with the parameters we rely on
    sig = inspect.signature(compat.v8DetectionLoss.get_assigned_targets_and_loss)
    assert list(sig.parameters)[:3] == ["self", "preds", "batch"]
    sig = inspect.signature(compat.BboxLoss.forward)
    assert list(sig.parameters) == ["self", "pred_dist", "pred_bboxes", "anchor_points", "target_bboxes",
                                    "target_scores", "target_scores_sum", "fg_mask", "imgsz", "stride"]
    for m in ("save_model", "_handle_nan_recovery", "optimizer_step", "_load_checkpoint_state", "resume_training"):
        assert hasattr(compat.BaseTrainer, m), m
    for key in compat.MIRRORED:
        cls, meth = key.split(".")
        assert hasattr(getattr(compat, cls), meth), key


def test_version_check_names_the_range():
    with pytest.raises(compat.UnsupportedUltralyticsError, match="8.4.150"):
        compat.check_ultralytics_version("8.3.99")
    with pytest.raises(compat.UnsupportedUltralyticsError):
        compat.check_ultralytics_version("8.5.0")
    assert compat.check_ultralytics_version("8.4.190") == "8.4.190"


def test_anchor_head_relies_on_these_upstream_names():
    # AnchorDetectionModel swaps Ultralytics' Detect after the build: it reads old.cv2[i][0].conv, old.i/.f/.stride
    m = compat.DetectionModel("yolov5n.yaml", nc=3, verbose=False)
    old = m.model[-1]
    assert isinstance(old, compat.Detect) and hasattr(old, "i") and hasattr(old, "f")
    assert all(hasattr(seq[0], "conv") for seq in old.cv2) and old.stride.tolist() == [8.0, 16.0, 32.0]
    # the trainer and validator call the model's loss with (y, raw) in eval mode and read items as a dict
    assert list(inspect.signature(compat.DetectionValidator.update_metrics).parameters) == ["self", "preds", "batch"]


def test_ignore_region_dataset_relies_on_these_upstream_names():
    # IgnoreRegionDataset hooks update_labels_info (run for every sample, mosaic partners included) and is built with
    # build_yolo_dataset's keyword arguments
    assert list(inspect.signature(compat.YOLODataset.update_labels_info).parameters) == ["self", "label"]
    params = inspect.signature(compat.build_yolo_dataset).parameters
    assert all(k in params for k in ("cfg", "img_path", "batch", "data", "mode", "rect", "stride"))


def test_letterbox_to_original_by_hand():
    import torch

    # a 200×100 (w×h) image letterboxed into 128×128: gain 0.64, image 128×64 at 32 px from the top
    rp = ((0.64, 0.64), (0.0, 32.0))
    b = torch.tensor([[64.0, 48.0, 96.0, 80.0],  # x 100..150, y 25..75 in the original
                      [-10.0, 0.0, 20.0, 40.0]])  # runs into the padding: clipped to the image
    out = compat.letterbox_to_original(b, (128, 128), (100, 200), rp)
    assert torch.allclose(out[0], torch.tensor([0.5, 0.25, 0.75, 0.75]))
    assert torch.allclose(out[1], torch.tensor([0.0, 0.0, 20 / 0.64 / 200, 8 / 0.64 / 100]))
    assert b[0, 0] == 64.0  # the input is not modified
    out = compat.letterbox_to_original(b.double(), [128, 128], [100, 200], rp)  # lists, other dtypes
    assert out.dtype == torch.float32


def test_global_rng_kept_restores_python_numpy_and_torch_even_on_error():
    import random

    import numpy as np
    import torch

    random.seed(1), np.random.seed(1), torch.manual_seed(1)
    want = (random.random(), float(np.random.rand()), float(torch.rand(())))
    random.seed(1), np.random.seed(1), torch.manual_seed(1)
    with compat.global_rng_kept():
        random.random(), np.random.rand(3), torch.rand(3)
    with pytest.raises(RuntimeError), compat.global_rng_kept():
        random.random(), np.random.rand(3), torch.rand(3)
        raise RuntimeError
    assert (random.random(), float(np.random.rand()), float(torch.rand(()))) == want
