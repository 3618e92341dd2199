# BDD100K detection (10 classes, official train/val split), made by:
#   python -m yolov5_coteach.convert bdd100k --src /data/bdd100k --out /data/bdd100k_yolo
path: bdd100k_yolo
train: images/train
val: images/val
names:
  0: pedestrian
  1: rider
  2: car
  3: truck
  4: bus
  5: train
  6: motorcycle
  7: bicycle
  8: traffic light
  9: traffic sign
prompts:
  0: ["a pedestrian", "a person walking"]
  1: ["a rider", "a person riding a motorcycle or bicycle"]
  2: ["a car"]
  3: ["a truck"]
  4: ["a bus"]
  5: ["a train", "a tram"]
  6: ["a motorcycle"]
  7: ["a bicycle"]
  8: ["a traffic light"]
  9: ["a traffic sign", "a road sign"]
