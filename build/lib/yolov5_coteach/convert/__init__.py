"""Converters from native dataset formats to YOLO datasets (STYLE.md §9: pure parse/format functions, I/O at the edges).

``python -m yolov5_coteach.convert {kitti,bdd100k,acdc,coco,mix,noise-report} ...`` — see ``__main__.py``.
Each converter writes ``OUT/images/{train,val}`` (links to the source images unless ``--copy``),
``OUT/labels/{train,val}`` and ``OUT/data.yaml`` whose class order and prompts are those of ``data/<name>.yaml``.
"""

from .common import ConversionStats, DatasetWriter, xyxy_to_yolo

__all__ = ["ConversionStats", "DatasetWriter", "xyxy_to_yolo"]
