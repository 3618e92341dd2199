"""Everything that depends on a given Ultralytics version, in one place (STYLE.md §4).

The plugin relies on a few private names and on the shape of ``v8DetectionLoss`` in Ultralytics 8.4. They are all
imported here; ``tests/test_compat.py`` imports each one, so an upgrade that moves them fails loudly in one spot.
"""

from __future__ import annotations

import logging
import random
import re
from contextlib import contextmanager

SUPPORTED_ULTRALYTICS = (">=8.4.150", "<8.5")
"""The Ultralytics range this plugin is tested on (pyproject pins the same range)."""


class UnsupportedUltralyticsError(ImportError):
    """Raised when the installed Ultralytics is outside ``SUPPORTED_ULTRALYTICS``."""


def _version_tuple(v: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", v)[:3])


def check_ultralytics_version(version: str | None = None) -> str:
    """Check that Ultralytics is in the supported range and return its version.

    Args:
        version (str, optional): Version to check; the installed one by default.

    Returns:
        (str): The checked version.

    Raises:
        UnsupportedUltralyticsError: With the supported range in the message.
    """
    if version is None:
        import ultralytics

        version = ultralytics.__version__
    v = _version_tuple(version)
    if not ((8, 4, 150) <= v < (8, 5, 0)):
        raise UnsupportedUltralyticsError(
            f"yolov5_coteach supports ultralytics {','.join(SUPPORTED_ULTRALYTICS)}, found {version}. "
            f"Install a supported release: pip install 'ultralytics{','.join(SUPPORTED_ULTRALYTICS)}'"
        )
    return version


ULTRALYTICS_VERSION = check_ultralytics_version()

# Private / semi-private Ultralytics symbols the plugin uses. Keep this list complete.
from ultralytics.cfg import cfg2dict, get_cfg
from ultralytics.data.build import build_dataloader, build_yolo_dataset  # noqa: E402
from ultralytics.data.dataset import YOLODataset  # noqa: E402
from ultralytics.utils import DEFAULT_CFG, DEFAULT_CFG_DICT, DEFAULT_CFG_KEYS  # noqa: E402
from ultralytics.engine.trainer import BaseTrainer  # noqa: E402
from ultralytics.models.yolo.detect import DetectionTrainer, DetectionValidator  # noqa: E402
from ultralytics.nn.modules.head import Detect  # noqa: E402
from ultralytics.nn.tasks import DetectionModel, Ensemble, load_checkpoint, yaml_model_load  # noqa: E402
from ultralytics.utils import LOGGER, RANK, __version__  # noqa: E402
from ultralytics.utils.loss import BboxLoss, DFLoss, E2ELoss, v8DetectionLoss  # noqa: E402
from ultralytics.utils.metrics import bbox_iou  # noqa: E402
from ultralytics.utils.ops import scale_boxes, xywh2xyxy, xyxy2xywh  # noqa: E402
from ultralytics.utils.tal import bbox2dist, make_anchors  # noqa: E402
from ultralytics.utils.torch_utils import (  # noqa: E402
    ModelEMA,
    convert_optimizer_state_dict_to_fp16,
    unwrap_model,
)

# Methods of upstream classes that our overrides mirror or call; checked by tests/test_compat.py.
MIRRORED = {
    "v8DetectionLoss.get_assigned_targets_and_loss": "ultralytics 8.4.190 utils/loss.py:423-490",
    "BaseTrainer.save_model": "ultralytics 8.4.190 engine/trainer.py:768-837",
    "BaseTrainer._handle_nan_recovery": "ultralytics 8.4.190 engine/trainer.py:1088-1126",
    "BaseTrainer.optimizer_step": "ultralytics 8.4.190 engine/trainer.py:909-920",
}


def letterbox_to_original(xyxy, img_hw, ori_hw, ratio_pad):
    """Boxes in a letterboxed batch image's pixels (xyxy) → normalised xyxy of the original image.

    ``img_hw`` is the batch image's (h, w), ``ori_hw`` the original image's and ``ratio_pad`` the dataset's
    ``((gain_h, gain_w), (pad_w, pad_h))`` of that image (Ultralytics' ``scale_boxes`` undoes the padding and the
    gain, then clips to the original image).

    Examples:
        >>> import torch
        >>> # a 100×50 image letterboxed into 64×64: gain 0.64, 16 px of padding above and below
        >>> b = torch.tensor([[0.0, 16.0, 32.0, 48.0]])
        >>> letterbox_to_original(b, (64, 64), (50, 100), ((0.64, 0.64), (0.0, 16.0))).tolist()
        [[0.0, 0.0, 0.5, 1.0]]
    """
    b = scale_boxes(tuple(img_hw), xyxy.clone().float(), tuple(ori_hw), ratio_pad=ratio_pad)
    h, w = ori_hw
    return b / b.new_tensor([w, h, w, h])


@contextmanager
def global_rng_kept():
    """Python's, NumPy's and torch's (CPU) global random states as they were on entry, restored on exit."""
    import numpy as np
    import torch

    py, npy = random.getstate(), np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        try:
            yield
        finally:
            random.setstate(py)
            np.random.set_state(npy)


def train_split_loader(trainer):
    """The train split as validation sees it (no augmentation, in order, in this process): the loader of the pair's own
    passes over its train images (the noise probe, the review, the mined pool).

    Ultralytics' dataset constructor draws from Python's global ``random`` (``check_file_speeds`` samples the files it
    times, ultralytics 8.4 data/base.py:226), and the train augmentation draws from the same stream after it. Built
    plainly, a loader that plain training does not build would change every augmentation after it, so a run's training
    would depend on whether the noise probe watches it. It is built with the global states kept.
    """
    with global_rng_kept():
        ds = trainer.build_dataset(trainer.data["train"], mode="val", batch=trainer.batch_size)
        return build_dataloader(ds, trainer.batch_size, 0, shuffle=False, rank=-1)


def check_ultralytics_args(args: dict) -> None:
    """Ultralytics' own checks of its keys and their value types (``get_cfg``), run before anything is built.

    Upstream raises ``SyntaxError`` for an unknown key (after logging the ``yolo`` command's help, which is not this
    tool's and is held back here) and ``TypeError`` / ``ValueError`` for a value of the wrong type or range. All three
    come out as one :class:`UltralyticsArgsError` with upstream's message; ``unknown`` names the unknown keys.
    ``args`` is not changed (upstream renames deprecated keys in place; a copy is checked).
    """
    level = LOGGER.level
    LOGGER.setLevel(logging.ERROR)  # the help text and deprecation warnings: the real build logs the warnings once
    try:
        get_cfg(DEFAULT_CFG, dict(args))
    except SyntaxError as e:  # ultralytics 8.4 cfg/__init__.py check_dict_alignment: "'x' is not a valid YOLO argument"
        msg = str(e.msg if e.msg else e).strip()
        raise UltralyticsArgsError(msg, [k for k in args if f"'{k}' is not a valid YOLO argument" in msg]) from None
    except (TypeError, ValueError) as e:
        raise UltralyticsArgsError(str(e).strip(), []) from None
    finally:
        LOGGER.setLevel(level)


class UltralyticsArgsError(ValueError):
    """An Ultralytics key that is unknown, or a value of the wrong type, found by :func:`check_ultralytics_args`."""

    def __init__(self, message: str, unknown: list[str]):
        super().__init__(message)
        self.unknown = unknown


def is_end2end_head(model) -> bool:
    """Return True for heads trained with the end-to-end (one-to-one + one-to-many) loss: YOLO26, YOLOv10."""
    head = model.model[-1]
    return getattr(head, "one2one_cv2", None) is not None or getattr(head, "end2end", False)
