"""Train two YOLO detectors on noisy (pseudo) labels with per-object co-teaching. See README.md."""

from yolov5_coteach.cli import cli

if __name__ == "__main__":
    cli()
