"""noisy_demo benchmark: does co-teaching close the gap between training on noisy and on clean labels?

Same model (yolov5n), epochs, seed, images; mAP on the clean demo val split. Runs, each in its own process:
clean (plain training on clean labels, the upper bound), noisy (plain on noisy, the paper's Base), per-image
co-teaching, per-object co-teaching with anchor and with object selection. Prints a table with the fraction of the
noisy→clean gap each method closes (on mAP50-95), and writes benchmarks/out/noisy_demo.json.

    python benchmarks/noisy_demo.py --epochs 25 --seeds 0
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RUNS = {
    "clean": ["--data", "data/demo_clean.yaml", "--mode", "none"],
    "noisy": ["--data", "data/demo.yaml", "--mode", "none"],
    "per-image": ["--data", "data/demo.yaml", "--mode", "per-image"],
    "per-object/anchor": ["--data", "data/demo.yaml", "--mode", "per-object", "--select", "anchor"],
    "per-object/object": ["--data", "data/demo.yaml", "--mode", "per-object", "--select", "object"],
}


def run_one(name: str, seed: int, args) -> dict:
    out = ROOT / "benchmarks" / "out" / "noisy_demo" / f"{name.replace('/', '_')}_s{seed}"
    done = out / "metrics.json"
    if done.exists() and not args.force:  # resumable: a finished run is not redone
        return json.loads(done.read_text())
    code = (
        "import json,sys; from yolov5_coteach.cli import get_args_parser, main, summary;"
        "t = main(get_args_parser().parse_args(sys.argv[1:])); print('@@' + json.dumps(summary(t)))"
    )
    cmd = [sys.executable, "-c", code, *RUNS[name], "--cfg", "yolov5n.yaml", "--imgsz", str(args.imgsz),
           "--epochs", str(args.epochs), "--batch-size", str(args.batch), "--seed", str(seed), "--device", "cpu",
           "--workers", "2", "--project", str(out.parent), "--name", out.name, "--exist-ok", "--no-plots",
           *args.extra]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    (out.parent / f"{out.name}.log").write_text(res.stdout[-20000:] + res.stderr[-20000:])
    line = [x for x in res.stdout.splitlines() if x.startswith("@@")]
    if res.returncode or not line:
        raise RuntimeError(f"{name} seed {seed} failed, see {out.parent / (out.name + '.log')}")
    s = json.loads(line[-1][2:])
    m = {"f": {k: s["f"][k] for k in ("metrics/mAP50(B)", "metrics/mAP50-95(B)")}}
    if "g" in s:
        m["g"] = {k: s["g"][k] for k in ("metrics/mAP50(B)", "metrics/mAP50-95(B)")}
    done.write_text(json.dumps(m))
    return m


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--epochs", type=int, default=25)
    p.add_argument("--imgsz", type=int, default=128)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--runs", nargs="+", default=list(RUNS))
    p.add_argument("--force", action="store_true")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more train_coteach.py flags")
    args = p.parse_args()
    results = {}
    for name in args.runs:
        for seed in args.seeds:
            results.setdefault(name, []).append(run_one(name, seed, args))
            print(name, seed, results[name][-1], flush=True)

    def mean(name, key, model="f"):
        vals = [r[model][key] for r in results.get(name, []) if model in r]
        return sum(vals) / len(vals) if vals else float("nan")

    key = "metrics/mAP50-95(B)"
    lo, hi = mean("noisy", key), mean("clean", key)
    print(f"\n| method | model | mAP50 | mAP50-95 | gap closed (50-95) |\n|---|---|---|---|---|")
    for name in results:
        for model in ("f", "g"):
            if not any(model in r for r in results[name]):
                continue
            v = mean(name, key, model)
            gap = (v - lo) / (hi - lo) if hi > lo else float("nan")
            print(f"| {name} | {model} | {mean(name, 'metrics/mAP50(B)', model):.3f} | {v:.3f} | {gap:+.0%} |")
    out = ROOT / "benchmarks" / "out" / "noisy_demo.json"
    out.write_text(json.dumps({"args": vars(args), "results": results}, indent=1))


if __name__ == "__main__":
    main()
