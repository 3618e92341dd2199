"""efficiency benchmark (the paper's latency section): OWLv2 vs YOLO on one device, side by side.

For each model: parameters, size in MB (fp32 weights), ms per image at batch 1 (after warm-up, median of runs),
FPS, and peak memory of inference on top of the loaded weights (CUDA: max_memory_allocated; CPU: peak RSS growth). OWLv2-base/16 at 960 px
(random weights, same cost), YOLO at 640 px.

    python benchmarks/efficiency.py --runs 5 --device cpu
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("YOLO_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _status_kib(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def run_child(name, args):
    import torch

    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    if name.startswith("owlv2"):
        from _owl import driving_frames, make_owlv2_base

        from yolov5_coteach.labeller import LabellerConfig, OwlLabeller, class_prompts

        d = make_owlv2_base(Path(tempfile.gettempdir()) / "owlv2_base_random_960")
        names = {0: "car", 1: "pedestrian", 2: "cyclist"}
        lab = OwlLabeller(LabellerConfig(model=str(d), prompts=class_prompts(names)), names, args.device)
        img = driving_frames(1)[0]
        model = lab.model
        step = lambda: lab.predict_raw([img])  # noqa: E731
    else:
        from yolov5_coteach.compat import DetectionModel

        model = DetectionModel(name, nc=7, verbose=False).eval().to(dev)
        x = torch.rand(1, 3, 640, 640, device=dev)

        def step():
            with torch.no_grad():
                model(x)
    params = sum(p.numel() for p in model.parameters())
    size_mb = sum(p.numel() * 4 for p in model.parameters()) / 2**20
    # peak memory: what inference allocates on top of the loaded weights, warm-up runs included
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        base = _status_kib("VmRSS") * 1024
    for _ in range(2):
        step()
    ts = []
    for _ in range(args.runs):
        t = time.perf_counter()
        step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    peak = (torch.cuda.max_memory_allocated() - base) if dev.type == "cuda" else (_status_kib("VmHWM") * 1024 - base)
    ms = sorted(ts)[len(ts) // 2] * 1e3
    return {"params": params, "size_mb": size_mb, "ms": ms, "fps": 1e3 / ms, "peak_mb": peak / 2**20}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--models", nargs="+", default=["owlv2-base-960", "yolov5m.yaml", "yolov5n.yaml"])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--child", default=None)
    args = p.parse_args()
    if args.child:
        print("@@" + json.dumps(run_child(args.child, args)))
        return
    rows = {}
    for m in args.models:  # each model in a fresh process, so peak memory is its own
        out = subprocess.run([sys.executable, __file__, "--child", m, "--runs", str(args.runs), "--threads",
                              str(args.threads), "--device", args.device], capture_output=True, text=True)
        line = [x for x in out.stdout.splitlines() if x.startswith("@@")]
        if not line:
            raise RuntimeError(f"{m} failed:\n{out.stderr[-3000:]}")
        rows[m] = json.loads(line[-1][2:])
    print(f"device {args.device}, {args.threads} threads, batch 1, median of {args.runs} runs after 2 warm-up runs")
    print("| model | params (M) | size fp32 (MB) | ms / image | FPS | peak inference memory (MB) |\n|---|---|---|---|---|---|")
    for m, r in rows.items():
        print(f"| {m} | {r['params'] / 1e6:.1f} | {r['size_mb']:.1f} | {r['ms']:.1f} | {r['fps']:.2f} | {r['peak_mb']:.0f} |")
    o = rows.get("owlv2-base-960")
    for m, r in rows.items():
        if o and m != "owlv2-base-960":
            print(f"{m} is {o['ms'] / r['ms']:.1f}x faster than OWLv2 with {o['params'] / r['params']:.1f}x fewer parameters")


if __name__ == "__main__":
    main()
