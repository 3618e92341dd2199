# KITTI 2D object detection, the paper's 7 classes (vague Misc and DontCare removed: a prompt cannot describe them).
# `train-coteach --data kitti.yaml` finds it under Ultralytics' datasets_dir/kitti_yolo; when it is missing, the
# download step below fetches Ultralytics' KITTI archive (5,985 train / 1,496 val) and drops `misc` (online only).
# Offline or with the official zips, make it yourself (each writes OUT/data.yaml):
#   python -m yolov5_coteach.convert kitti-yolo --src kitti.zip --out DATASETS_DIR/kitti_yolo   (Ultralytics' archive)
#   python -m yolov5_coteach.convert kitti --src /data/kitti --out /data/kitti_yolo   (official zips, seeded 80:20)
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
download: |
  from yolov5_coteach.convert.kitti_yolo import download
  download(yaml["path"])
