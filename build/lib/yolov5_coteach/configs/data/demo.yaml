# Built-in demo: generated deterministically on first use by yolov5_coteach.demo.make_demo (a few seconds).
# Train labels carry VLM-like noise (missed objects, loose boxes, wrong classes, boxes on look-alike distractors);
# val labels are clean. The relative `path:` puts it under Ultralytics' datasets_dir (`yolo settings`), never inside
# the installed package; a ./coteach_demo folder in the current directory is used instead if there is one.
path: coteach_demo
train: demo/images/train
val: demo/images/val
names:
  0: car
  1: person
  2: sign
prompts:
  0: ["a car"]
  1: ["a person"]
  2: ["a round traffic sign"]
download: |
  from yolov5_coteach.demo import make_demo
  make_demo(yaml["path"] / "demo")
