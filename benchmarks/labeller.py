"""labeller benchmark: our OWLv2 labeller vs the straightforward per-image use of transformers, side by side.

Naive path (as peer tools do): per image, processor(text, image) -> model(...) (text re-encoded every time) ->
post_process_grounded_object_detection -> threshold -> NMS. Ours: text encoded once, images batched, the image
processor on the device; optional fast modes (int8 dynamic quantisation of the linear layers, bf16, ``skip``: the
vision tower on the image's patch rows/columns only, ``--skip-padding``). Same images,
same full-size OWLv2-base/16 architecture at 960 px (random weights: speed does not depend on them). Agreement: for
every image, the share of the naive path's top-100 boxes that our path reproduces within 1 pixel (all corners),
and the largest per-class score difference; for ``skip`` (fewer patches) the naive path's top-100 among the
patches it keeps, also as the share with IoU > 0.9.

    python benchmarks/labeller.py --images 4 --threads 2
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _owl import driving_frames, make_owlv2_base  # noqa: E402

NAMES = {0: "car", 1: "van", 2: "truck", 3: "pedestrian", 4: "person sitting", 5: "cyclist", 6: "tram"}


def naive(model_dir, images, texts, device):
    import torchvision
    from transformers import Owlv2ForObjectDetection, Owlv2Processor

    proc = Owlv2Processor.from_pretrained(model_dir)
    model = Owlv2ForObjectDetection.from_pretrained(model_dir).eval().to(device)
    out_boxes = []
    t = time.perf_counter()
    for im in images:
        with torch.no_grad():
            inp = proc(text=[texts], images=[im], return_tensors="pt", truncation=True).to(device)
            out = model(**inp)
        r = proc.post_process_grounded_object_detection(out, threshold=0.0, target_sizes=[im.shape[:2]])[0]
        k = torchvision.ops.batched_nms(r["boxes"], r["scores"], r["labels"], 0.5)
        out_boxes.append((r["boxes"].cpu(), r["scores"].cpu(), k))
    return (time.perf_counter() - t) / len(images), out_boxes


def ours(model_dir, images, prompts, device, batch, **kw):
    from yolov5_coteach.labeller import LabellerConfig, OwlLabeller

    lab = OwlLabeller(LabellerConfig(model=str(model_dir), prompts=prompts, **kw), NAMES, device)
    lab.predict_raw(images[:1])  # warm-up (also done for naive below, by its first image being timed: see notes)
    t = time.perf_counter()
    raw = []
    for s in range(0, len(images), batch):
        raw += lab.predict_raw(images[s:s + batch])
    return (time.perf_counter() - t) / len(images), raw


def agreement(ref, raw, w, h, index=None):
    """Share of the reference top-100 boxes reproduced within 1 px and (of those at least 1 px in size) with IoU > 0.9,
    and the max score difference.

    ``index`` (optional) maps each of our patches to the reference's patch (``skip``: the kept rows and columns).
    """
    import torchvision

    shares, ious, dscore = [], [], 0.0
    for (rb, rs, _), (b, sc, _) in zip(ref, raw):
        rb = rb.clone()
        rb[:, [0, 2]] = rb[:, [0, 2]].clamp(0, w)
        rb[:, [1, 3]] = rb[:, [1, 3]].clamp(0, h)
        if index is not None:
            rb, rs = rb[index], rs[index]
        top = rs.argsort(descending=True)[:100]
        # boxes are per patch in the same order in both paths: compare patch by patch
        diff = (rb[top] - b[top]).abs().max(-1).values
        shares.append(float((diff <= 1.0).float().mean()))
        real = ((rb[top, 2:] - rb[top, :2]) >= 1.0).all(-1)  # IoU is undefined for boxes squashed into the padding
        iou_pairs = torchvision.ops.box_iou(rb[top][real], b[top][real]).diagonal()
        ious.append(float((iou_pairs > 0.9).float().mean()) if real.any() else float("nan"))
        dscore = max(dscore, float((rs[top] - sc.max(-1).values[top]).abs().max()))
    return float(np.mean(shares)), float(np.mean(ious)), dscore


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--images", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--modes", nargs="+", default=["fp32", "skip", "int8", "bf16"])
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    d = make_owlv2_base(Path(tempfile.gettempdir()) / "owlv2_base_random_960")
    images = driving_frames(args.images + 1)
    from yolov5_coteach.labeller import class_prompts

    prompts = class_prompts(NAMES)
    texts = [p for c in sorted(prompts) for p in prompts[c]]
    naive(d, images[:1], texts, args.device)  # warm-up
    t_naive, ref = naive(d, images[1:], texts, args.device)
    h, w = images[0].shape[:2]
    print(f"OWLv2-base/16 @960 (random weights), {args.images} frames {w}x{h}, {len(texts)} prompts, "
          f"device {args.device}, {torch.get_num_threads()} threads")
    print("| path | s / image | images / s | speed-up | top-100 boxes within 1 px | IoU > 0.9 | max score diff |")
    print("|---|---|---|---|---|---|---|")
    print(f"| naive transformers, per image | {t_naive:.2f} | {1 / t_naive:.3f} | 1.00x | - | - | - |")
    from yolov5_coteach.labeller import image_patch_grid

    g = 960 // 16
    rows, cols = image_patch_grid([(h, w)], 960, 16)
    kept = (torch.arange(rows)[:, None] * g + torch.arange(cols)[None]).view(-1)
    for mode in args.modes:
        kw = {"fp32": {}, "int8": {"quantize": "int8"}, "bf16": {"dtype": "bf16"}, "fp16": {"dtype": "fp16"},
              "skip": {"skip_padding": True}}[mode]
        try:
            t, raw = ours(d, images[1:], prompts, args.device, args.batch, **kw)
        except Exception as e:  # noqa: BLE001 - a mode the device lacks is reported, not fatal
            print(f"| ours, {mode} | failed: {type(e).__name__}: {e} | | | | |")
            continue
        share, iou, ds = agreement(ref, raw, w, h, kept if mode == "skip" else None)
        print(f"| ours, batch {args.batch}, {mode} | {t:.2f} | {1 / t:.3f} | {t_naive / t:.2f}x | {share:.1%} | "
              f"{iou:.1%} | {ds:.2e} |")


if __name__ == "__main__":
    main()
