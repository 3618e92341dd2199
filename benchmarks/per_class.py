"""Per-class mAP50-95 of finished runs (issue 15): which class does a method lose or win?

The demo's overall mAP is the mean of three classes of very different difficulty (the thin "person" is far harder
than "car" and "sign"), and a selection that concentrates its drops on one class shows in that class's AP long before
it shows in the mean. Each run's ``best.pt`` (and ``best_g.pt`` for a pair) is validated again on the run's own val
split, same image size, offline; the pair's number is the mean of f and g.

    python benchmarks/per_class.py benchmarks/out/noisy_demo/noisy_miss-0.3_e25_i128_s0 \
        benchmarks/out/noisy_demo/per-object_object_miss-0.3_e25_i128_balance_s0
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml


def per_class(run: Path, device: str = "cpu") -> dict[str, float]:
    """Mean over the run's models of each class's mAP50-95, plus ``all``."""
    from ultralytics import YOLO

    args = yaml.safe_load((run / "args.yaml").read_text())
    out: dict[str, list[float]] = {}
    for w in ("best.pt", "best_g.pt"):
        p = run / "weights" / w
        if not p.is_file():
            continue
        m = YOLO(str(p)).val(data=args["data"], imgsz=args["imgsz"], batch=args.get("batch", 32), device=device,
                             plots=False, verbose=False, workers=0, project=str(run / "per_class"), exist_ok=True)
        for i, name in m.names.items():
            out.setdefault(name, []).append(float(m.box.maps[i]))
        out.setdefault("all", []).append(float(m.box.map))
    return {k: sum(v) / len(v) for k, v in out.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    from yolov5_coteach.offline import offline_env

    offline_env()  # before ultralytics is imported
    rows = {r.name: per_class(r, args.device) for r in args.runs}
    names = list(dict.fromkeys(k for v in rows.values() for k in v))
    print("| run | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
    for r, v in rows.items():
        print(f"| {r} | " + " | ".join(f"{v.get(n, float('nan')):.3f}" for n in names) + " |")


if __name__ == "__main__":
    main()
