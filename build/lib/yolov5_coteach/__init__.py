"""yolov5_coteach: per-object co-teaching of two YOLO detectors on VLM pseudo labels.

Importing the package imports nothing heavy and patches nothing; the trainer pulls in Ultralytics.
"""

from .config import CoTeachConfig
from .schedule import forget_rate, num_keep
from .selection import aggregate_per_object, aggregate_terms, candidate_scores, combine_terms, normalized_rank, select_small_loss

__all__ = [
    "CoTeachConfig",
    "CoTeachTrainer",
    "aggregate_per_object",
    "aggregate_terms",
    "candidate_scores",
    "combine_terms",
    "forget_rate",
    "num_keep",
    "normalized_rank",
    "select_small_loss",
]


def __getattr__(name):
    if name == "CoTeachTrainer":  # lazy: keeps `import yolov5_coteach` free of Ultralytics
        from .trainer import CoTeachTrainer

        return CoTeachTrainer
    raise AttributeError(name)
