"""Label a YOLO dataset with OWLv2 text prompts into pseudo labels. See README.md ("Labelling")."""

from yolov5_coteach.label_dataset import get_args_parser, main

if __name__ == "__main__":
    main(get_args_parser().parse_args())
