"""Run chosen noisy_demo runs, without the references noisy_demo.py trains first (their digits are known).

    python benchmarks/some_runs.py --jobs 2 miss-0.3:plain:0:pu30:--miss-rate,0.3 \
        miss-0.3:defaults:1:pu15:--miss-rate,0.15

Each run is ``PROFILE:RUN:SEED[:TAG[:EXTRA]]``: a noisy_demo profile and run name (``clean-labels``: the demo's clean
labels as a profile, so a co-teaching run with --extra can train on them), the seed, the name suffix and the extra
train_coteach.py flags joined by commas. Same settings as ``noisy_demo.py --jobs 2 --threads 1 --workers 1`` at 25
epochs and 128 px, so the runs land in (and are reused from) the same folders. Prints f, g and f+g mAP50-95 of
``best.pt`` and the mean of the last 5 epochs.
"""

import argparse
import json
import sys
from argparse import Namespace
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import noisy_demo  # noqa: E402


def parse(spec: str) -> tuple[str, str, int, str, str]:
    """``PROFILE:RUN:SEED[:TAG[:EXTRA]]`` → its five parts, or a clear error naming the spec."""
    profile, name, seed, tag, extra = (spec.split(":", 4) + ["", ""])[:5]
    if profile not in noisy_demo.PROFILES or name not in noisy_demo.RUNS or not seed.isdigit():
        raise SystemExit(f"some_runs: error: unknown profile or run, or a seed that is no integer, in {spec!r} "
                         f"(profiles: {', '.join(noisy_demo.PROFILES)}; runs: {', '.join(noisy_demo.RUNS)})")
    return profile, name, int(seed), tag, extra


def run(spec: str, epochs: int) -> str:
    profile, name, seed, tag, extra = parse(spec)
    a = Namespace(epochs=epochs, imgsz=128, batch=32, cfg="yolov5n.yaml", profile=profile, threads=1, workers=1,
                  tag=tag, extra=extra.split(",") if extra else [], force=False)
    r = noisy_demo.run_one(name, seed, a)
    if "g" in r:
        r["f+g"] = {k: (r["f"][k] + r["g"][k]) / 2 for k in r["f"] if k in r["g"]}
    cells = {m: {"best": round(r[m]["metrics/mAP50-95(B)"], 4), "last5": round(r[m].get("last5", float("nan")), 4)}
             for m in ("f", "g", "f+g") if m in r}
    line = f"{spec} {json.dumps(cells)}"
    print(line, flush=True)
    return line


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="PROFILE:RUN:SEED[:TAG[:EXTRA]]")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--epochs", type=int, default=25)
    args = p.parse_args()
    for spec in args.runs:  # every spec checked before the first run starts, not when its turn comes
        parse(spec)
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        list(pool.map(lambda s: run(s, args.epochs), args.runs))


if __name__ == "__main__":
    main()
