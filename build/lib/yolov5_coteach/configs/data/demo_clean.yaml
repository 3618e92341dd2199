# The demo with CLEAN train labels (same images, hard-linked): the upper bound of the noisy_demo benchmark.
# Same dataset root as demo.yaml (under Ultralytics' datasets_dir).
path: coteach_demo
train: demo/clean/images/train
val: demo/images/val
names:
  0: car
  1: person
  2: sign
download: |
  from yolov5_coteach.demo import make_demo
  make_demo(yaml["path"] / "demo")
