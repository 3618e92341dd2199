# The paper's "Base": plain training of one model on pseudo labels, from scratch, 200 epochs, YOLOv5 scratch-high
# augmentation. Same trainer as co-teaching (coteach_mode: none), so comparisons are like for like. Gains: each head's
# own (see hyp.coteach.yaml).
epochs: 200
scale: 0.9
mixup: 0.1
copy_paste: 0.1
pretrained: false
coteach_mode: none # CLI: --mode none
