# ACDC (fog, night, rain, snow) detection, made by:
#   python -m yolov5_coteach.convert acdc --src /data/acdc --out /data/acdc_yolo
# (the image -> condition map is written to /data/acdc_yolo/meta.json)
path: acdc_yolo
train: images/train
val: images/val
names:
  0: person
  1: rider
  2: car
  3: truck
  4: bus
  5: train
  6: motorcycle
  7: bicycle
prompts:
  0: ["a person", "a pedestrian"]
  1: ["a rider", "a person riding a motorcycle or bicycle"]
  2: ["a car"]
  3: ["a truck"]
  4: ["a bus"]
  5: ["a train", "a tram"]
  6: ["a motorcycle"]
  7: ["a bicycle"]
