"""Noise-profile sweep (issue 15): which noise does co-teaching help on, and does it ever make a detector worse?

For every profile of ``noisy_demo.PROFILES`` asked for (one noise knob at a time at two levels, the default mix and
the harsh mix), Base (plain training on the noisy labels) and the co-teaching variants are trained on the same images
and seeds; the gap each closes between Base and plain training on clean labels (mAP50-95 on the clean val split, the
pair's mean f+g) is printed as a table and drawn as a heat map. Each run is cached by ``noisy_demo.run_one``
(``benchmarks/out/noisy_demo/``), so an interrupted sweep resumes where it stopped; ``--jobs 2 --threads 1`` runs two
at a time on a 2-core machine.

    python benchmarks/noise_sweep.py --jobs 2 --threads 1 --workers 1
    python benchmarks/noise_sweep.py --profiles harsh loose-all-0.3 --runs noisy per-object/object per-object/split
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from noisy_demo import PROFILES, RUNS, run_one  # noqa: E402

KEY = "metrics/mAP50-95(B)"
DEFAULT_PROFILES = ["default", "harsh", "loose-all-0.15", "loose-all-0.3", "miss-0.15", "miss-0.3", "wrong-0.15",
                    "wrong-0.3", "bg-0.5", "bg-1.5", "distractor-0.5", "distractor-1.0"]


def score(r: dict, key: str = KEY) -> float:
    """A run's number: the pair's mean for co-teaching (f+g), the single model otherwise."""
    ms = [r[m][key] for m in ("f", "g") if m in r]
    return sum(ms) / len(ms)


def gap_table(results: dict, profiles: list[str], runs: list[str], seeds: list[int], key: str = KEY) -> dict:
    """Per profile and run: mean mAP50-95, its seed half-range, and the gap closed ``(v − noisy) / (clean − noisy)``.

    ``key``: ``metrics/mAP50-95(B)`` (the final validation of ``best.pt``) or ``last5`` (the mean of the last 5
    epochs' validation, ``noisy_demo.with_last_epochs``)."""
    score_ = lambda r: score(r, key)  # noqa: E731
    clean = [score_(results["clean", "default", s]) for s in seeds if ("clean", "default", s) in results]
    hi = sum(clean) / len(clean) if clean else float("nan")
    table = {}
    for prof in profiles:
        noisy = [score_(results["noisy", prof, s]) for s in seeds if ("noisy", prof, s) in results]
        lo = sum(noisy) / len(noisy) if noisy else float("nan")
        for run in runs:
            v = [score_(results[run, prof, s]) for s in seeds if (run, prof, s) in results]
            if not v:
                continue
            m = sum(v) / len(v)
            table[prof, run] = {"map": m, "spread": (max(v) - min(v)) / 2, "n": len(v),
                                "gap": (m - lo) / (hi - lo) if hi > lo else float("nan"), "vs_base": m - lo}
    return table


def heatmap(table: dict, profiles: list[str], runs: list[str], path: Path) -> None:
    """Gap closed per profile (rows) and method (columns), red = worse than Base."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cols = [r for r in runs if r not in ("clean", "noisy")]
    a = np.array([[table.get((p, r), {}).get("gap", np.nan) for r in cols] for p in profiles])
    fig, ax = plt.subplots(figsize=(1.6 * len(cols) + 2, 0.45 * len(profiles) + 1.5))
    im = ax.imshow(a, cmap="RdYlGn", vmin=-0.5, vmax=0.5, aspect="auto")
    ax.set_xticks(range(len(cols)), cols, rotation=20, ha="right")
    ax.set_yticks(range(len(profiles)), profiles)
    for i in range(len(profiles)):
        for j in range(len(cols)):
            if not np.isnan(a[i, j]):
                ax.text(j, i, f"{a[i, j]:+.0%}", ha="center", va="center", fontsize=8)
    fig.colorbar(im, ax=ax, label="gap closed (mAP50-95)")
    ax.set_title("co-teaching vs plain training on noisy labels")
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--profiles", nargs="+", default=DEFAULT_PROFILES, choices=list(PROFILES))
    p.add_argument("--runs", nargs="+", default=["noisy", "per-image", "per-object/object", "per-object/split"],
                   choices=list(RUNS))
    p.add_argument("--epochs", type=int, default=25)
    p.add_argument("--imgsz", type=int, default=128)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--cfg", default="yolov5n.yaml")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--force", action="store_true")
    p.add_argument("--cached-only", action="store_true", help="only tabulate finished runs, train nothing")
    p.add_argument("--estimate", choices=("best", "last5"), default="best",
                   help="each run's number: the final validation of best.pt, or the mean of its last 5 epochs")
    p.add_argument("--tag", default="", help="name suffix of the co-teaching runs (use with --extra)")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more train_coteach.py flags (co-teaching runs)")
    args = p.parse_args()
    runs = list(dict.fromkeys(["noisy", *args.runs]))
    jobs = [("clean", "default", s) for s in args.seeds]
    jobs += [(r, prof, s) for prof in args.profiles for r in runs for s in args.seeds]  # profile by profile
    results, failed = {}, []

    def one(job):
        run, prof, seed = job
        return run_one(run, seed, argparse.Namespace(**{**vars(args), "profile": prof}))

    from noisy_demo import profile_yaml
    from ultralytics.data.utils import check_det_dataset

    if not args.cached_only:
        check_det_dataset(str(ROOT / "data" / "demo.yaml"))  # the built-in demo, generated once before runs race
        for prof in dict.fromkeys(j[1] for j in jobs):  # and each profile's data
            profile_yaml(prof, clean=False)
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        futs = {j: pool.submit(one, j) for j in jobs}
        for j, f in futs.items():
            try:
                results[j] = f.result()
                print(*j, f"{score(results[j]):.4f}", flush=True)
            except RuntimeError as e:  # one failed run is reported, the sweep goes on
                failed.append(str(e))
                print(f"FAILED {j}: {e}", flush=True)
    key = KEY if args.estimate == "best" else "last5"
    table = gap_table(results, args.profiles, runs, args.seeds, key)
    print(f"\n{args.cfg}, seeds {args.seeds}, {args.epochs} epochs, imgsz {args.imgsz}; mAP50-95 (f+g for pairs; "
          f"{'best.pt' if key == KEY else 'mean of the last 5 epochs'}), gap closed between Base (noisy) and clean")
    print("| profile | " + " | ".join(runs) + " |\n|---|" + "---|" * len(runs))
    for prof in args.profiles:
        cells = []
        for r in runs:
            t = table.get((prof, r))
            cells.append("–" if t is None else f"{t['map']:.3f}" + ("" if r == "noisy" else f" ({t['gap']:+.0%})"))
        print(f"| {prof} | " + " | ".join(cells) + " |")
    out = ROOT / "benchmarks" / "out"
    tag = f"_{args.tag}" if args.tag else ""
    (out / f"noise_sweep{tag}.json").write_text(json.dumps(
        {"args": vars(args), "table": {f"{p}|{r}": v for (p, r), v in table.items()}, "failed": failed}, indent=1))
    heatmap(table, args.profiles, runs, out / f"noise_sweep{tag}.png")
    print(f"wrote {out / f'noise_sweep{tag}.json'} and .png; {len(failed)} failed")


if __name__ == "__main__":
    main()
