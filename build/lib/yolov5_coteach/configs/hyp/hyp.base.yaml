# The paper's "Base": plain training of one model on pseudo labels, from scratch, 200 epochs, YOLOv5 scratch-high
# augmentation. Same trainer as co-teaching (mode: none), so comparisons are like for like.
epochs: 200
box: 7.5
cls: 0.5
dfl: 1.5
scale: 0.9
mixup: 0.1
copy_paste: 0.1
pretrained: false
coteach_mode: none # CLI: --mode none
