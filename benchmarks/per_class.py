"""Per-class AP50 and mAP50-95 of finished runs (issues 15, 12): which class does a method lose or win, and how?

The demo's overall mAP is the mean of three classes of very different difficulty (the thin "person" is far harder
than "car" and "sign"), and a selection that concentrates its drops on one class shows in that class's AP long before
it shows in the mean. Each run's ``best.pt`` (and ``best_g.pt`` for a pair) is validated again on the run's own val
split, same image size, offline; the pair's number is the mean of f and g. Each cell is ``AP50 / AP50-95``: a
class that loses both lost detections (missed or misnamed objects); one that keeps its AP50 and loses its AP50-95 lost
localisation (its boxes are found but drawn worse).

    python benchmarks/per_class.py benchmarks/out/noisy_demo/noisy_miss-0.3_e25_i128_s0 \
        benchmarks/out/noisy_demo/per-object_object_miss-0.3_e25_i128_balance_s0
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml


def class_aps(box, names: dict[int, str]) -> dict[str, tuple[float, float]]:
    """``{class name: (AP50, AP50-95)}`` from a validator's ``box`` metric (Ultralytics' ``Metric``: its ``ap50`` and
    ``ap`` are per row j, and row j is class ``ap_class_index[j]``) and its ``names``."""
    return {names[int(c)]: (float(box.ap50[j]), float(box.ap[j])) for j, c in enumerate(box.ap_class_index)}


def per_class(run: Path, device: str = "cpu") -> dict[str, tuple[float, float]]:
    """Mean over the run's models of each class's ``(AP50, AP50-95)``, plus ``all``.

    A class with no val object is left out (Ultralytics has no AP for it).
    """
    from ultralytics import YOLO

    args = yaml.safe_load((run / "args.yaml").read_text())
    out: dict[str, list[tuple[float, float]]] = {}
    for w in ("best.pt", "best_g.pt"):
        p = run / "weights" / w
        if not p.is_file():
            continue
        m = YOLO(str(p)).val(data=args["data"], imgsz=args["imgsz"], batch=args.get("batch", 32), device=device,
                             plots=False, verbose=False, workers=0, project=str(run / "per_class"), exist_ok=True)
        for name, aps in class_aps(m.box, m.names).items():
            out.setdefault(name, []).append(aps)
        out.setdefault("all", []).append((float(m.box.map50), float(m.box.map)))
    return {k: (sum(a for a, _ in v) / len(v), sum(b for _, b in v) / len(v)) for k, v in out.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    from yolov5_coteach.offline import offline_env

    offline_env()  # before ultralytics is imported
    rows = {r.name: per_class(r, args.device) for r in args.runs}
    names = list(dict.fromkeys(k for v in rows.values() for k in v))
    nan = (float("nan"), float("nan"))
    print("AP50 / AP50-95\n| run | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
    for r, v in rows.items():
        print(f"| {r} | " + " | ".join("{:.3f} / {:.3f}".format(*v.get(n, nan)) for n in names) + " |")


if __name__ == "__main__":
    main()
