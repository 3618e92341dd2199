# The paper's detector: the original anchor-based YOLOv5 (v6.0+ layout) with an objectness head.
# Ported from ultralytics/yolov5 models/yolov5{n,s,m,l,x}.yaml (AGPL-3.0, commit 5081342f04fb287fc2e5f2b5a4e06752b7937b1c);
# the scale comes from the name, e.g. 'yolov5m-anchor.yaml' -> m, as Ultralytics does for its own yamls.
# Backbone and neck are Ultralytics' v5 layers (same modules and parameter names as upstream); the last layer is
# built as yolov5_coteach.anchor.AnchorDetect from the `anchors` below (upstream's Detect).
nc: 80
scales: # [depth, width, max_channels], upstream depth_multiple / width_multiple
  n: [0.33, 0.25, 1024]
  s: [0.33, 0.50, 1024]
  m: [0.67, 0.75, 1024]
  l: [1.00, 1.00, 1024]
  x: [1.33, 1.25, 1024]
anchors: # pixels at the input scale, 3 per level
  - [10, 13, 16, 30, 33, 23] # P3/8
  - [30, 61, 62, 45, 59, 119] # P4/16
  - [116, 90, 156, 198, 373, 326] # P5/32

backbone:
  - [-1, 1, Conv, [64, 6, 2, 2]] # 0-P1/2
  - [-1, 1, Conv, [128, 3, 2]] # 1-P2/4
  - [-1, 3, C3, [128]]
  - [-1, 1, Conv, [256, 3, 2]] # 3-P3/8
  - [-1, 6, C3, [256]]
  - [-1, 1, Conv, [512, 3, 2]] # 5-P4/16
  - [-1, 9, C3, [512]]
  - [-1, 1, Conv, [1024, 3, 2]] # 7-P5/32
  - [-1, 3, C3, [1024]]
  - [-1, 1, SPPF, [1024, 5]] # 9

head:
  - [-1, 1, Conv, [512, 1, 1]]
  - [-1, 1, nn.Upsample, [None, 2, "nearest"]]
  - [[-1, 6], 1, Concat, [1]] # cat backbone P4
  - [-1, 3, C3, [512, False]] # 13
  - [-1, 1, Conv, [256, 1, 1]]
  - [-1, 1, nn.Upsample, [None, 2, "nearest"]]
  - [[-1, 4], 1, Concat, [1]] # cat backbone P3
  - [-1, 3, C3, [256, False]] # 17 (P3/8-small)
  - [-1, 1, Conv, [256, 3, 2]]
  - [[-1, 14], 1, Concat, [1]] # cat head P4
  - [-1, 3, C3, [512, False]] # 20 (P4/16-medium)
  - [-1, 1, Conv, [512, 3, 2]]
  - [[-1, 10], 1, Concat, [1]] # cat head P5
  - [-1, 3, C3, [1024, False]] # 23 (P5/32-large)
  - [[17, 20, 23], 1, Detect, [nc]] # replaced by AnchorDetect(nc, anchors, ch)
