"""Train two YOLO detectors on noisy (pseudo) labels with per-object co-teaching. See README.md."""

from yolov5_coteach.cli import get_args_parser, main

if __name__ == "__main__":
    main(get_args_parser().parse_args())
