"""What to ship: model f, model g, or their ensemble? Measured on the noisy_demo runs (run that benchmark first).

For each pair — the two co-trained models of a co-teaching run, and as the fair baseline two plain models trained on
the same noisy labels with different seeds (same training cost: two models) — prints mAP on the clean demo val
split of each member, of the per-anchor mean ensemble and of the pooled-NMS ensemble, and the inference time of
the ensemble relative to one model (measured side by side in this run).

    python benchmarks/ensemble.py --pair per-object_object_s0 --pair noisy_s0,noisy_s1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RUNS = ROOT / "benchmarks" / "out" / "noisy_demo"


def members(spec: str) -> list[Path]:
    """``run`` -> its best.pt and best_g.pt; ``runA,runB`` -> each run's best.pt."""
    names = spec.split(",")
    if len(names) == 1:
        return [RUNS / names[0] / "weights" / "best.pt", RUNS / names[0] / "weights" / "best_g.pt"]
    return [RUNS / n / "weights" / "best.pt" for n in names]


def latency(model, imgsz: int, n: int = 30) -> float:
    x = torch.rand(1, 3, imgsz, imgsz)
    with torch.no_grad():
        for _ in range(3):
            model(x)
        t = time.perf_counter()
        for _ in range(n):
            model(x)
    return (time.perf_counter() - t) / n


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--pair", action="append", required=True, help="a co-teaching run, or two runs joined by ','")
    p.add_argument("--data", default=str(ROOT / "data" / "demo_clean.yaml"))
    p.add_argument("--imgsz", type=int, default=128)
    args = p.parse_args()
    from yolov5_coteach.compat import load_checkpoint
    from yolov5_coteach.offline import offline_env
    from yolov5_coteach.ensemble import DetectorEnsemble, validate

    offline_env()
    key = "metrics/mAP50-95(B)"
    print("| pair | f | g | mean ensemble | NMS ensemble |\n|---|---|---|---|---|")
    out = {}
    for spec in args.pair:
        ws = members(spec)
        ms = [load_checkpoint(str(w), device="cpu")[0].float().eval() for w in ws]
        res = [validate(m, args.data, args.imgsz) for m in ms]
        for kind in ("mean", "nms"):
            res.append(validate(DetectorEnsemble(ms, kind), args.data, args.imgsz))
        out[spec] = [{k: r[k] for k in ("metrics/mAP50(B)", key)} for r in res]
        print(f"| {spec} | " + " | ".join(f"{r['metrics/mAP50(B)']:.3f} / {r[key]:.3f}" for r in res) + " |", flush=True)
    ms = [load_checkpoint(str(w), device="cpu")[0].float().eval() for w in members(args.pair[0])]
    t1, t2 = [], []
    for _ in range(3):  # interleaved: noise on a shared machine hits both alike
        t1.append(latency(ms[0], args.imgsz))
        t2.append(latency(DetectorEnsemble(ms, "mean"), args.imgsz))
    ratio = sorted(t2)[1] / sorted(t1)[1]
    print(f"\n(mAP50 / mAP50-95 on {Path(args.data).name})\ninference, batch 1, {args.imgsz} px, CPU: one model "
          f"{sorted(t1)[1] * 1e3:.1f} ms, mean ensemble {sorted(t2)[1] * 1e3:.1f} ms ({ratio:.2f}x)")
    (ROOT / "benchmarks" / "out" / "ensemble.json").write_text(json.dumps({"pairs": out, "latency_ratio": ratio}))


if __name__ == "__main__":
    main()
