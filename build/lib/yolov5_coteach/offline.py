"""Opt-in offline mode for our entry points (``--offline``): imports nothing, so it can run before Ultralytics.

Nothing here runs on import or by default: a user with internet gets Ultralytics' and Hugging Face's normal
behaviour (weight downloads, dataset ``download:`` steps). The tests and CI set the same variables themselves.
"""

from __future__ import annotations

import os

OFFLINE_ENV = {
    "YOLO_OFFLINE": "1",  # Ultralytics: no DNS probe, no downloads, no telemetry (read when ultralytics is imported)
    "YOLO_AUTOINSTALL": "0",  # no pip auto-install of missing packages
    "ULTRALYTICS_SKIP_REQUIREMENTS_CHECKS": "1",
    "HF_HUB_OFFLINE": "1",  # transformers: local checkpoints only
}


def offline_env() -> None:
    """Set the offline variables of this process where the user has not set them (an explicit choice wins).

    Call before ultralytics is imported: ``YOLO_OFFLINE`` is read at import time.
    """
    for k, v in OFFLINE_ENV.items():
        os.environ.setdefault(k, v)
