"""Label a YOLO dataset with OWLv2 text prompts into pseudo labels. See README.md ("Labelling")."""

from yolov5_coteach.label_dataset import cli

if __name__ == "__main__":
    cli()
