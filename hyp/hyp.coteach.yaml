# Per-object co-teaching, the paper's settings (../shared/method.md). Ultralytics keys and co-teaching keys together;
# train_coteach.py splits them (co-teaching keys never reach Ultralytics' own config).
#
# Loss gains are not set here: each head takes its own unless you pass them (--set box=... cls=...).
# - the anchor-based YOLOv5 (the default --cfg yolov5m-anchor.yaml, the paper's model): the paper's
#   lambda_box 0.05, lambda_cls 0.3 and objectness `obj` 0.7 (YOLOv5 hyp.scratch-high), scaled as upstream's train.py
#   (box x 3/nl, cls x nc/80 x 3/nl, obj x (imgsz/640)^2 x 3/nl);
# - the anchor-free heads (--cfg yolov5m.yaml = YOLOv5u, yolov8*, yolo11*): Ultralytics' box 7.5, cls 0.5, dfl 1.5 (no
#   objectness; its class BCE over all anchors plays both roles and is normalised differently, so the paper's numbers
#   do not transfer).
# The paper's lambdas are also the weights of the SELECTION loss l_sel = sel_box*(1-CIoU) + sel_cls*BCE(hard label),
# computed as YOLOv5 defines its terms, for both heads.

# --- Ultralytics training keys (as YOLOv5's hyp.scratch-high: from scratch, scale 0.9, mixup 0.1) ---
epochs: 300 # paper: 300 epochs for co-teaching
scale: 0.9
mixup: 0.1
copy_paste: 0.1
pretrained: false # from scratch, as in the paper

# --- co-teaching keys (yolov5_coteach.config.CoTeachConfig) ---
coteach_mode: per-object # per-object | per-image | none (CLI: --mode)
select: object # object (whole boxes) | anchor
select_loss: box+cls # the paper's best l_sel (ablation: box 31.45, cls 4.5, box+cls 46.61 KITTI mAP50)
select_signal: hard # paper's definitions; noise-probe AUROC 0.73 vs 0.52 for 'weighted' (assigner-weighted terms)
# How the terms make one score per box: the paper's lambda-sum, each term averaged over the box's anchors.
# max-rank (each term ranked in the batch, a box scores its worse rank) with min (best anchor) finds the noise
# better (probe AUROC 0.80 vs 0.72) but did not train better models (README "Why these defaults"), so it stays opt-in.
select_combine: sum # sum (paper) | max-rank
object_reduce: mean # mean (paper) | min | max | sum
# Beyond the paper (issue 15): the batch is ranked on each box's score over its class's median score, so the hardest
# class is not the first to go (the paper's raw ranking, 'none', dropped 60 % of the demo's person boxes on labels with
# no noisy box); README "Why these defaults".
select_balance: median # median | none (paper) | class
drop_rule: peer # peer (paper: the peer's ranking drops a box) | both (only a box both models rank worst is dropped)
# Anchor-free head: Ultralytics' gains. 'noisy' (box 3.0, dfl 3.0) trains faster on noisy boxes in 25 epochs but is
# no better at 50 and costs at 100 (README "Training length"), so it is opt-in since session 12.
box_gains: ultralytics # ultralytics (box 7.5, dfl 1.5 unless given) | noisy (3.0, 3.0)
# Beyond the paper (issues 12, 15): objects both models detect at >= 0.5 that no label covers become boxes once the
# forget rate is on (missed objects are no longer taught as background); null is the paper. README "Why these defaults".
mine_conf: 0.5 # null (paper) | a confidence in (0, 1)
# Beyond the paper (issue 12): where both models name the same other class for a box at >= class_conf, its class
# target moves that far toward it, ramped like the forget rate (wrong-class labels: +58 % of their gap vs +22 %
# without; README "Why these defaults"). 0 is the paper.
class_correct: 1.0 # 0 (paper) | strength in (0, 1]
class_conf: 0.5 # the probability both models need for the other class
# Beyond the paper (issue 12): from T_k on and every 5 epochs after, both EMA models review the given labels and the
# run trains on their refinement (a class both name, a box moved 0.8 of the way to the pair's detection, objects both
# find); each refinement starts again from the given labels. null is the paper. README "Why these defaults".
refine_every: 5 # null (paper) | epochs
noise_rate: 0.2 # r_hat
# ramp_epochs: T_k. Unset here so it defaults to half of --epochs (the paper's 150 of 300).
sel_box: 0.05 # lambda_box in l_sel (select_combine: sum; max-rank needs no lambda)
sel_cls: 0.3 # lambda_cls in l_sel
