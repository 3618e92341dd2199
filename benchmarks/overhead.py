"""overhead benchmark: one co-teaching training step vs one plain single-model step, same batch, one run.

Step = forward + loss + backward + SGD step. Three variants, timed interleaved in one process (noise hits all
alike): ``single`` (one DetectionModel, upstream v8DetectionLoss), ``pair@0`` (the pair at forget rate 0: two
plain losses), ``pair`` (co-teaching at r_e = 0.2: peer scoring + selection + masked losses). Peak memory of the
step is measured in fresh subprocesses (CPU: peak RSS growth over the set-up; CUDA: max_memory_allocated).

    python benchmarks/overhead.py --imgsz 128 --batch 16 --steps 20
    python benchmarks/overhead.py --cfg yolov5n-anchor.yaml   # the anchor head (single = its ComputeLoss)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("YOLO_OFFLINE", "1")


def build(variant, imgsz, batch, device, cfg):
    import torch

    from yolov5_coteach.anchor import AnchorDetectionModel, is_anchor_cfg
    from yolov5_coteach.compat import DetectionModel, get_cfg
    from yolov5_coteach.config import CoTeachConfig
    from yolov5_coteach.pair import CoTeachPair

    def model(seed):
        torch.manual_seed(seed)
        anchor = is_anchor_cfg(cfg)  # the anchor-based YOLOv5: its own loss (ComputeLoss) and gains
        m = (AnchorDetectionModel if anchor else DetectionModel)(cfg, nc=3, verbose=False).to(device)
        m.args = get_cfg(overrides={"box": 0.05, "cls": 0.3, "imgsz": imgsz} if anchor else None)
        return m.train()

    torch.manual_seed(0)
    n = 6 * batch
    b = {
        "img": torch.rand(batch, 3, imgsz, imgsz, device=device),
        "batch_idx": torch.arange(batch, device=device).repeat_interleave(6).float(),
        "cls": torch.randint(0, 3, (n, 1), device=device).float(),
        "bboxes": torch.cat([torch.rand(n, 2) * 0.6 + 0.2, torch.rand(n, 2) * 0.2 + 0.05], 1).to(device),
    }
    if variant == "single":
        net = model(0)
    else:
        net = CoTeachPair(model(0), model(1), CoTeachConfig(select="object"))
        net.rate = 0.0 if variant == "pair@0" else 0.2
    opt = torch.optim.SGD(net.parameters(), lr=1e-3, momentum=0.9)

    def step():
        loss, _ = net.loss(b) if variant != "single" else net.loss(b)
        loss.sum().backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    return step


def sync(device):
    import torch

    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def measure_memory(variant, args):
    """Child process: peak memory of training steps of one variant."""
    import torch

    step = build(variant, args.imgsz, args.batch, args.device, args.cfg)
    if args.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        for _ in range(3):
            step()
        sync(args.device)
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    # CPU: reset the kernel's peak-RSS mark after set-up and one warm step (model, grads and optimizer state exist),
    # so the peak counts what the steps themselves allocate on top (activations, loss, selection).
    import ctypes
    import gc

    step()
    gc.collect()
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    base = _status_kib("VmRSS")
    for _ in range(3):
        step()
    return (_status_kib("VmHWM") - base) / 1024


def _status_kib(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--imgsz", type=int, default=128)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--device", default="cpu")
    p.add_argument("--cfg", default="yolov5n.yaml")
    p.add_argument("--memory-child", default=None)
    args = p.parse_args()
    if args.memory_child:
        print(json.dumps({"mib": measure_memory(args.memory_child, args)}))
        return
    import torch

    variants = ("single", "pair@0", "pair")
    steps = {v: build(v, args.imgsz, args.batch, args.device, args.cfg) for v in variants}
    for v in variants:  # warm-up
        steps[v]()
        steps[v]()
    times = {v: [] for v in variants}
    for _ in range(args.steps):
        for v in variants:
            sync(args.device)
            t = time.perf_counter()
            steps[v]()
            sync(args.device)
            times[v].append(time.perf_counter() - t)
    med = {v: sorted(x)[len(x) // 2] for v, x in times.items()}
    mem = {}
    for v in variants:
        out = subprocess.run([sys.executable, __file__, "--memory-child", v, "--imgsz", str(args.imgsz), "--batch",
                              str(args.batch), "--device", args.device, "--cfg", args.cfg],
                             capture_output=True, text=True, check=True)
        mem[v] = json.loads(out.stdout.strip().splitlines()[-1])["mib"]
    print(f"device {args.device} ({torch.get_num_threads()} threads), {args.cfg}, batch {args.batch}, "
          f"imgsz {args.imgsz}, median of {args.steps} interleaved steps")
    print("| variant | step ms | time vs single | peak step memory MiB | memory vs single |\n|---|---|---|---|---|")
    for v in variants:
        print(f"| {v} | {med[v] * 1e3:.1f} | {med[v] / med['single']:.3f}x | {mem[v]:.0f} | {mem[v] / mem['single']:.3f}x |")
    print(f"selection overhead (pair vs pair@0): {med['pair'] / med['pair@0'] - 1:+.1%}")


if __name__ == "__main__":
    main()
