"""Which selection signal finds which noise? AUROC per noise type of every l_sel variant, from saved weights.

Offline companion of the noise probe (``yolov5_coteach/instrument.py``): loads a judge model and a student model
(for co-teaching: the peer judges this model's positives; one model judging itself is the "small-loss on a model
trained on the noisy labels" view), runs them over the demo's noisy train split without augmentation and scores
every labelled box with each term (``box`` = 1 − CIoU, ``cls`` = hard-label BCE, ``dfl``), with the paper's λ mix,
and with mean / min / max over the box's anchors. Prints, for each variant, the AUROC of each noise type against
the clean boxes and the precision and recall of dropping the top ``--rates`` shares.

    python benchmarks/selection_signal.py --judge runs/x/weights/last_g.pt --student runs/x/weights/last.pt
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from yolov5_coteach.instrument import TYPES, auroc, selection_quality  # noqa: E402
from yolov5_coteach.schedule import estimate_noise_rate  # noqa: E402
from yolov5_coteach.selection import candidate_scores  # noqa: E402

# l_sel variants: name -> (λ per term, combine); the paper's mix first. Scored per mini-batch, as in training.
VARIANTS = {
    "box+cls (paper λ)": ({"box": 0.05, "cls": 0.3}, "sum"),
    # the paper's λ after YOLOv5 train.py's gain scaling (cls × nc/80, both × 3/nl): what l_sel would weigh if the
    # paper's code took the model's loss gains (issue 13); demo nc = 3, and KITTI's nc = 7 for comparison
    "box+cls (λ scaled, nc=3)": ({"box": 0.05, "cls": 0.3 * 3 / 80}, "sum"),
    "box+cls (λ scaled, nc=7)": ({"box": 0.05, "cls": 0.3 * 7 / 80}, "sum"),
    "box": ({"box": 1.0}, "sum"),
    "cls": ({"cls": 1.0}, "sum"),
    "dfl": ({"dfl": 1.0}, "sum"),
    "box+cls (λ 1:1)": ({"box": 1.0, "cls": 1.0}, "sum"),
    "box+cls (max-rank)": ({"box": 1.0, "cls": 1.0}, "max-rank"),
    "box+cls+dfl (max-rank)": ({"box": 1.0, "cls": 1.0, "dfl": 1.0}, "max-rank"),
}
REDUCES = ("mean", "min", "max")


def load(path: str):
    from ultralytics.nn.tasks import load_checkpoint

    model, _ = load_checkpoint(path, device="cpu")
    return model.float().eval()


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--judge", required=True, help="weights that compute the loss")
    p.add_argument("--student", default=None, help="weights whose assignment defines the positives (default: judge)")
    p.add_argument("--data", default=str(ROOT / "data" / "demo.yaml"))
    p.add_argument("--imgsz", type=int, default=128)
    p.add_argument("--rates", type=float, nargs="+", default=[0.2, 0.35], help="drop shares to report precision at")
    p.add_argument("--json", default=None, help="write the table as JSON here")
    args = p.parse_args()

    from ultralytics.cfg import get_cfg
    from ultralytics.data import build_dataloader, build_yolo_dataset
    from ultralytics.data.utils import check_det_dataset

    from yolov5_coteach.offline import offline_env
    from yolov5_coteach.loss import build_loss_family

    offline_env()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    cfg = get_cfg(overrides={"imgsz": args.imgsz, "mode": "val"})
    data = check_det_dataset(args.data)
    judge = load(args.judge)
    student = load(args.student) if args.student else judge
    for m in (judge, student):
        m.args = cfg
    fam_j, fam_s = build_loss_family(judge), build_loss_family(student)
    noise = json.loads((Path(data["train"]).parent.parent / "noise.json").read_text())["images"]
    ds = build_yolo_dataset(cfg, data["train"], 32, data, mode="val", stride=32)
    loader = build_dataloader(ds, 32, 0, shuffle=False, rank=-1)
    scores = {(v, r): [] for v in VARIANTS for r in REDUCES}
    tags = []
    with torch.no_grad():
        for batch in loader:
            batch["img"] = batch["img"].float() / 255
            n_t = int(batch["cls"].shape[0])
            d_j, d_s = fam_j.decode(judge(batch["img"])), fam_s.decode(student(batch["img"]))
            a = fam_s.assign(d_s, batch)
            terms = fam_j.selection_terms(d_j, a, batch, "hard")
            rows = {}
            for row, b in enumerate(batch["batch_idx"].long().tolist()):
                rows.setdefault(b, []).append(row)
            valid = []
            for b, rr in rows.items():
                t = noise.get(Path(batch["im_file"][b]).stem, {}).get("tags")
                if t is not None and len(t) == len(rr):
                    valid += rr
                    tags += t
            for (v, r), store in scores.items():
                w, combine = VARIANTS[v]
                obj, has = candidate_scores(terms, w, a.fg_rows, n_t, r, combine)
                store.append(torch.where(has, obj, torch.full_like(obj, float("nan"))).numpy()[valid])
    tags_arr = np.array(tags)
    clean = tags_arr == "clean"
    counts = {t: int(sum(t in x.split("+") for x in tags)) for t in TYPES}
    print(f"{len(tags)} boxes ({1 - clean.mean():.1%} noisy): {int(clean.sum())} clean, " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    print(f"judge {args.judge}\nstudent {args.student or args.judge}\n")
    print(f"| l_sel | reduce | AUROC all | " + " | ".join(f"AUROC {t}" for t in TYPES) + " | "
          + " | ".join(f"precision@{r:g} | recall@{r:g}" for r in args.rates) + " | r̂ estimate |")
    print("|---|---|---|" + "---|" * len(TYPES) + "---|---|" * len(args.rates) + "---|")
    table = []
    for (name, r), parts in scores.items():
        s = np.concatenate(parts)
        ok = ~np.isnan(s)
        row = {"l_sel": name, "reduce": r, "auroc": auroc(s[ok], ~clean[ok])}
        for t in TYPES:
            m = (np.array([t in x.split("+") for x in tags_arr]) | clean) & ok
            row[f"auroc_{t}"] = auroc(s[m], ~clean[m])
        for rate in args.rates:
            q = selection_quality(s, tags, rate)
            row[f"precision@{rate:g}"], row[f"recall@{rate:g}"] = q["precision"], q["recall"]
        # 2-component mixture on the losses (meaningless on ranks, which are uniform by construction)
        row["r_hat"] = estimate_noise_rate(s) if VARIANTS[name][1] == "sum" else float("nan")
        table.append(row)
        print(f"| {name} | {r} | {row['auroc']:.3f} | " + " | ".join(f"{row[f'auroc_{t}']:.3f}" for t in TYPES) + " | "
              + " | ".join(f"{row[f'precision@{x:g}']:.3f} | {row[f'recall@{x:g}']:.3f}" for x in args.rates)
              + f" | {row['r_hat']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "counts": counts, "table": table}, indent=1))


if __name__ == "__main__":
    main()
