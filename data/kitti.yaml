# KITTI 2D object detection as a YOLO dataset, made by:
#   python -m yolov5_coteach.convert kitti --src /data/kitti --out /data/kitti_yolo   (seeded 80:20 split)
# which writes /data/kitti_yolo/data.yaml with an absolute `path:`. To use this file instead, set `path:` below.
# Vague classes Misc and DontCare are removed (the paper: a prompt cannot describe them).
path: kitti_yolo # dataset root (relative paths resolve under Ultralytics' datasets_dir)
train: images/train
val: images/val
names:
  0: Car
  1: Van
  2: Truck
  3: Pedestrian
  4: Person_sitting
  5: Cyclist
  6: Tram
# OWLv2 text prompts per class (label_owlv2.py); several prompts per class are max-aggregated
prompts:
  0: ["a car", "a passenger car on the road"]
  1: ["a van", "a minivan"]
  2: ["a truck", "a lorry"]
  3: ["a pedestrian", "a person walking"]
  4: ["a person sitting", "a seated person"]
  5: ["a cyclist", "a person riding a bicycle"]
  6: ["a tram", "a streetcar"]
