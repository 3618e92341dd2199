"""noisy_demo benchmark: does co-teaching close the gap between training on noisy and on clean labels?

Same model (yolov5n), epochs, seed, images; mAP on the clean demo val split. Runs, each in its own process:
clean (plain training on clean labels, the upper bound), noisy (plain on noisy, the paper's Base), per-image
co-teaching, per-object co-teaching with anchor and with object selection. Prints a table with the fraction of the
noisy→clean gap each method closes (on mAP50-95), and writes benchmarks/out/noisy_demo.json.

    python benchmarks/noisy_demo.py --epochs 25 --seeds 0
    python benchmarks/noisy_demo.py --cfg yolov5n-anchor.yaml --seeds 0 1 2 --jobs 2 --threads 1 --workers 1
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from yolov5_coteach.experiments import PAPER_METHOD as _PAPER  # noqa: E402  (one definition of "the paper's method")
from yolov5_coteach.experiments import PAPER_TRAINING as _PLAIN  # noqa: E402
RUNS = {
    # plain training as the paper's (Ultralytics' loss gains: the Base of every table below)
    "clean": ["--mode", "none", *_PLAIN],
    "noisy": ["--mode", "none", *_PLAIN],
    # plain training with the package's defaults (the noisy-label loss gains, issue 12); takes --extra, like the pairs
    "plain": ["--mode", "none"],
    # the paper's methods: its raw ranking, no mining, no class correction and no in-run refinement pinned (the
    # package's defaults are the class-median ranking, mining, class correction and --refine-every 5, issues 12 and
    # 15; --extra --select-balance median --mine-conf 0.5 --class-correct 1 --refine-every 5, appended after these,
    # measures them)
    "per-image": ["--mode", "per-image", "--mine-conf", "off", "--class-correct", "0", "--refine-every", "off",
                  *_PLAIN],
    "per-object/anchor": ["--mode", "per-object", "--select", "anchor", *_PAPER],
    "per-object/object": ["--mode", "per-object", "--select", "object", *_PAPER],
    "per-object/split": ["--mode", "per-object", "--select", "object", "--drop-terms", "split", *_PAPER],
    # the package's own defaults, nothing pinned: what `train-coteach` does with no flag (--extra adds options to it,
    # so an option measured "on the defaults" cannot silently run on the paper's ranking instead)
    "defaults": ["--mode", "per-object"],
    # the pair's own control (session 48): two plain models trained in lockstep from the pair's two initialisations
    # (f: the seed, g: seed + 1000), the images in the same order and the same augmentations (since session 49 the
    # pair's own passes keep the global RNG, so f is Base bit for bit; before, f was a second sample of plain
    # training, tests/test_train_e2e.py). At forget rate 0 nothing is dropped, mined or class-corrected (each model's
    # loss is upstream's, tests/test_loss.py) and --refine-every off refines nothing.
    # Base is one model from f's initialisation only, so a pair's f+g against Base also measures how good g's
    # initialisation happened to be; against this control (noisy labels, and "clean-pair" on clean labels) it does
    # not. --runs pair-plain clean-pair adds the paired gap column.
    # --miss-rate 0: the two models train as Base does (the pair's missed-object prior is the package's since session
    # 59, not the control's)
    "pair-plain": ["--mode", "per-object", "--noise-rate", "0", "--refine-every", "off", "--miss-rate", "0"],
    "clean-pair": ["--mode", "per-object", "--noise-rate", "0", "--refine-every", "off", "--miss-rate", "0"],
}
# the references: never given --extra or --tag; the clean ones train on the clean labels of any profile
PAIRED = ("pair-plain", "clean-pair")  # the pair's controls, not run unless named in --runs
REFERENCES = ("clean", "noisy", *PAIRED)
CLEAN = ("clean", "clean-pair")
# noise profiles: the demo's default mix, one noise type at a time (same images and clean labels), and "harsh", a mix
# like the independent benchmark of issue 15 (every box loose, many misses, random background boxes). "miss" uses the
# default mix's own rate: the part of its gap that no box selection can touch (nothing is there to drop). The sweep
# (benchmarks/noise_sweep.py) adds two levels of each knob.
_OFF = {"miss": 0.0, "loose": 0.0, "wrong": 0.0, "halluc": 0.0, "background": 0.0}
PROFILES = {
    "default": {},
    # every rate 0: the clean labels as a profile, so a co-teaching run (with --extra) can train on them
    "clean-labels": dict(_OFF),
    "miss": {**_OFF, "miss": 0.15},
    "loose": {**_OFF, "loose": 0.5},
    "wrong": {**_OFF, "wrong": 0.3},
    "halluc": {**_OFF, "halluc": 1.0},
    "harsh": {"miss": 0.25, "loose": 1.0, "loose_scale": 0.2, "wrong": 0.15, "halluc": 0.5, "background": 1.0},
    # a held-out mix no option was tuned on (session 47): many misses, half the boxes a little loose, some of everything
    "mix-b": {"miss": 0.3, "loose": 0.5, "loose_scale": 0.2, "wrong": 0.2, "halluc": 0.3, "background": 0.5},
    # systematic noise (session 57), as a VLM's is more often than random: small objects missed (longer side under
    # 0.18 of the image: ~90 % of the signs, ~30 % of the persons, ~5 % of the cars), one prompt absorbing the others
    # (persons and signs labelled "car"), and a held-out mix of both with loose boxes and look-alikes
    "miss-small": {**_OFF, "miss": 0.05, "small_side": 0.18, "miss_small": 0.5},
    "confuse-car": {**_OFF, "wrong": 0.3, "wrong_to": 0},
    "mix-c": {"miss": 0.05, "small_side": 0.18, "miss_small": 0.4, "loose": 0.4, "loose_scale": 0.25, "wrong": 0.15,
              "wrong_to": 0, "halluc": 0.5, "background": 0.3},
    # the sweep: one knob at a time, two non-zero levels
    "loose-all-0.15": {**_OFF, "loose": 1.0, "loose_scale": 0.15},
    "loose-all-0.3": {**_OFF, "loose": 1.0, "loose_scale": 0.3},
    "miss-0.15": {**_OFF, "miss": 0.15},
    "miss-0.3": {**_OFF, "miss": 0.3},
    "wrong-0.15": {**_OFF, "wrong": 0.15},
    "wrong-0.3": {**_OFF, "wrong": 0.3},
    "bg-0.5": {**_OFF, "background": 0.5},
    "bg-1.5": {**_OFF, "background": 1.5},
    "distractor-0.5": {**_OFF, "halluc": 0.5},
    "distractor-1.0": {**_OFF, "halluc": 1.0},
}


def profile_yaml(profile: str, clean: bool) -> str:
    """Data yaml of a noise profile (generated once under benchmarks/out/datasets/)."""
    if profile == "default" or clean:  # clean labels do not depend on the profile
        return "data/demo_clean.yaml" if clean else "data/demo.yaml"
    import yaml

    from yolov5_coteach.demo import NAMES, make_demo
    from yolov5_coteach.noise import NoiseRates

    root = ROOT / "benchmarks" / "out" / "datasets" / profile
    make_demo(root, rates=NoiseRates(**PROFILES[profile]))
    y = root / "demo.yaml"
    y.write_text(yaml.safe_dump({"path": str(root), "train": "images/train", "val": "images/val", "names": NAMES}))
    return str(y)


def run_one(name: str, seed: int, args) -> dict:
    tag = "" if args.cfg == "yolov5n.yaml" else "_" + Path(args.cfg).stem  # every run of another model has its own
    tag += "" if args.profile == "default" or name in CLEAN else f"_{args.profile}"
    tag += f"_e{args.epochs}_i{args.imgsz}"  # a cached run is reused only for the same length and size
    if args.tag and name not in REFERENCES:
        tag += f"_{args.tag}"
    out = ROOT / "benchmarks" / "out" / "noisy_demo" / f"{name.replace('/', '_')}{tag}_s{seed}"
    done = out / "metrics.json"
    data = profile_yaml(args.profile, clean=name in CLEAN)
    flags = ["--data", data, *RUNS[name], "--cfg", args.cfg, "--imgsz", str(args.imgsz),
             "--epochs", str(args.epochs), "--batch-size", str(args.batch), "--seed", str(seed), "--device", "cpu",
             "--workers", str(args.workers), *(["--threads", str(args.threads)] if args.threads else []),
             "--project", str(out.parent), "--name", out.name, "--exist-ok", "--no-plots",
             *([] if name in REFERENCES else args.extra)]
    if done.exists() and not args.force:  # resumable: a finished run is not redone, unless its settings are not these
        changed = stale_keys(out, flags, args.epochs)
        if not changed:
            moved = environment_changes(out)
            if moved:  # same settings, other machine: fine at 25 epochs, less so on long runs (benchmarks/README.md)
                print(f"{out.name}: reused, but trained in another environment ({', '.join(moved)}); runs repeat "
                      f"exactly only on one machine", flush=True)
            return with_last_epochs(json.loads(done.read_text()), out)
        why = f"{out.name}: trained with other settings ({', '.join(changed)}; the package's defaults changed?)"
        if getattr(args, "cached_only", False):  # a re-tabulation touches nothing
            raise RuntimeError(f"{name} seed {seed}: {why}; run it again without --cached-only")
        aside = out.with_name(f"{out.name}.stale{len(list(out.parent.glob(out.name + '.stale*')))}")
        print(f"{why}, moved to {aside.name} and run again", flush=True)
        out.rename(aside)  # never lose a finished run; and Ultralytics would append to its results.csv
    if getattr(args, "cached_only", False):
        raise RuntimeError(f"{name} seed {seed}: not run yet ({out.name})")
    code = (
        "import json,sys; from yolov5_coteach.cli import get_args_parser, main, summary;"
        "t = main(get_args_parser().parse_args(sys.argv[1:]));"
        "print('@@' + json.dumps({**summary(t), 'rounds': getattr(t, 'rounds', [])}))"
    )
    cmd = [sys.executable, "-c", code, *flags]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    (out.parent / f"{out.name}.log").write_text(res.stdout[-20000:] + res.stderr[-20000:])
    line = [x for x in res.stdout.splitlines() if x.startswith("@@")]
    if res.returncode or not line:
        raise RuntimeError(f"{name} seed {seed} failed, see {out.parent / (out.name + '.log')}")
    s = json.loads(line[-1][2:])
    m = final_metrics(s)
    if len(s.get("rounds", [])) > 1:  # --refine-rounds: the result is the last round's, trained in a folder of its own
        m["run"] = Path(s["save_dir"]).name
        m["rounds"] = [{"run": Path(r["save_dir"]).name, **final_metrics(r)} for r in s["rounds"]]
    (out / "env.json").write_text(json.dumps(environment()))  # before metrics.json, the mark of a finished run
    done.write_text(json.dumps(m))
    return with_last_epochs(m, out)


def environment() -> dict:
    """What a run's numbers depend on besides its code and its settings: the libraries and the CPU.

    On one machine a run repeats exactly (every epoch's losses and metrics, bit for bit; session 23 reran the
    session-12 commit and today's at 50 epochs). Across machines it does not: the same code and flags gave
    0.581 / 0.570 mAP50-95 on the machine of sessions 11-12 and 0.568 / 0.565 on this one (benchmarks/README.md).
    Each run records this beside its metrics, and a cached run from another environment is reported when it is reused.
    """
    import platform
    from importlib import metadata

    def version(*dists: str) -> str:
        for d in dists:
            try:
                return metadata.version(d)
            except metadata.PackageNotFoundError:
                continue
        return "none"

    from ultralytics.utils.cpu import CPUInfo  # the CPU's model name on every OS (Ultralytics' own reading)

    flags = set()
    try:  # the SIMD set decides which kernels run; Linux only (elsewhere it reads "none")
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            if key.strip() == "flags":
                flags = set(val.split())
                break
    except OSError:
        pass
    simd = sorted(flags & {"avx", "avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile"})
    return {"python": platform.python_version(), "torch": version("torch"), "torchvision": version("torchvision"),
            "ultralytics": version("ultralytics"), "numpy": version("numpy"),
            "opencv": version("opencv-python-headless", "opencv-python"), "machine": platform.machine(),
            "cpu": CPUInfo.name(), "simd": " ".join(simd) or "none"}


def environment_changes(out: Path) -> list[str]:
    """Keys of ``environment()`` on which the finished run in ``out`` differs from this machine (``env.json``)."""
    saved = out / "env.json"
    if not saved.exists():
        return ["env.json missing"]
    was, now = json.loads(saved.read_text()), environment()
    return [f"{k} {was.get(k)} -> {now[k]}" for k in now if was.get(k) != now[k]]


# what a run without a peer (--mode none / soft) reads of the co-teaching settings: its other keys may differ freely
_PEERLESS = ("coteach_mode", "box_gains", "obj", "anchor_t", "autoanchor", "cpu_threads", "soft_min_score")
# settings of an option that nothing reads while the option is off (0, None, "none", False)
_GATED = {"class_conf": "class_correct", "correct_conf": "box_correct", "correct_gate": "box_correct",
          "agree_margin": "box_correct", "agree_floor": "box_correct", "judge_epoch": "select_judges",
          "review_conf": "review", "extent_conf": "extent_iou", "extent_class": "extent_iou"}
# a key whose default is not the behaviour of the runs that predate it: what those runs did (session 32 made
# extent_class "other" the default; the extent runs of sessions 30-31 kept every confirmed extent)
_BEFORE_THE_KEY = {"extent_class": "any"}


def stale_keys(out: Path, flags: list[str], epochs: int) -> list[str]:
    """Co-teaching settings on which the finished run in ``out`` (its ``coteach.yaml``) differs from what ``flags``
    resolve to today, with the package's current defaults; ``[]`` when it is the same run.

    A run is cached by its name, and a name such as ``defaults`` means "the package's defaults" of the day it ran:
    after a default changes, its old folder is another method. A run without ``coteach.yaml`` cannot be checked and
    counts as stale. Not compared: a key the saved file lacks (the run predates it; a new key's default keeps the old
    behaviour, unless ``_BEFORE_THE_KEY`` says what the old behaviour was), a setting of an option that is off in both
    (``_GATED``: ``class_conf`` without class correction), and for runs without a peer everything but ``_PEERLESS``."""
    import yaml

    from yolov5_coteach.cli import get_args_parser, resolve_overrides
    from yolov5_coteach.config import CoTeachConfig, split_overrides

    saved = out / "coteach.yaml"
    if not saved.exists():
        return ["coteach.yaml missing"]
    was = {**_BEFORE_THE_KEY, **(yaml.safe_load(saved.read_text()) or {})}
    ct = split_overrides(resolve_overrides(get_args_parser().parse_args(flags)))[1]
    now = CoTeachConfig.from_dict(ct).resolve_ramp(epochs).to_dict()
    off = lambda d, k: d.get(k) in (0, None, "none", False)  # noqa: E731
    keys = _PEERLESS if now["coteach_mode"] in ("none", "soft") else now
    return [k for k in keys if k in was and was[k] != now[k]
            and not (k in _GATED and off(was, _GATED[k]) and off(now, _GATED[k]))]


LAST = 5  # epochs averaged by the second estimate (issue 15's independent benchmark reads the mean of the last 5)


def final_metrics(s: dict) -> dict:
    """The two mAPs of each model in a run's :func:`yolov5_coteach.cli.summary`."""
    return {role: {k: s[role][k] for k in ("metrics/mAP50(B)", "metrics/mAP50-95(B)")} for role in ("f", "g")
            if role in s}


def with_last_epochs(m: dict, out: Path) -> dict:
    """Add each model's mean validation mAP50-95 over the last ``LAST`` epochs (``results.csv``) as ``last5``.

    The final validation of ``best.pt`` picks the best epoch on the very split it reports, and at 25 epochs the
    per-epoch values still move by ±0.01–0.04: a mean over the last epochs is the steadier of the two estimates.
    A run of several refinement rounds (``m["run"]``, ``m["rounds"]``) reads each round's own ``results.csv``, so
    its ``last5`` is the last round's, as its ``best.pt`` numbers are.
    """
    for r in m.get("rounds", []):
        with_last_epochs(r, out.parent / r["run"])
    csv = out.parent / m.get("run", out.name) / "results.csv"
    if not csv.exists():
        return m
    import pandas as pd

    rows = pd.read_csv(csv).rename(columns=str.strip).tail(LAST)
    for model, col in (("f", "metrics/mAP50-95(B)"), ("g", "metrics_g/mAP50-95(B)")):
        if model in m and col in rows:
            m[model]["last5"] = float(rows[col].mean())
    return m


def gap_closed(v: float, lo: float, hi: float) -> float:
    """The share of the gap from ``lo`` (noisy) to ``hi`` (clean) that ``v`` closes; NaN without a gap."""
    return (v - lo) / (hi - lo) if hi > lo else float("nan")


def paired_gap(v: float, lo: float, hi: float, model: str) -> str:
    """The table cell of the gap a pair's f+g closes between the pair's own controls (pair-plain's and clean-pair's
    f+g): the same two initialisations at both ends. Empty for a single model's row.

        >>> paired_gap(0.45, 0.40, 0.50, "f+g"), paired_gap(0.45, 0.40, 0.50, "f"), paired_gap(0.45, 0.5, 0.5, "f+g")
        (' +50% |', ' |', ' nan |')
    """
    if model != "f+g":
        return " |"
    return f" {gap_closed(v, lo, hi):+.0%} |" if hi > lo else " nan |"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--epochs", type=int, default=25)
    p.add_argument("--imgsz", type=int, default=128)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--cfg", default="yolov5n.yaml", help="model (yolov5n-anchor.yaml: the paper's anchor-based head)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (each in its own process; use --threads 1)")
    p.add_argument("--runs", nargs="+", default=[r for r in RUNS if r not in PAIRED],
                   help="add pair-plain clean-pair for the paired gap (two more pair runs per seed)")
    p.add_argument("--profile", choices=list(PROFILES), default="default", help="noise profile of the train labels")
    p.add_argument("--force", action="store_true")
    p.add_argument("--threads", type=int, default=None, help="CPU threads per run (default: all cores)")
    p.add_argument("--workers", type=int, default=2, help="dataloader workers per run")
    p.add_argument("--tag", default="", help="name suffix of the co-teaching runs (use with --extra)")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more train_coteach.py flags (co-teaching runs)")
    args = p.parse_args()
    from concurrent.futures import ThreadPoolExecutor

    refs = ["clean", "noisy", *[r for r in PAIRED if r in args.runs]]
    names = list(dict.fromkeys([*refs, *args.runs]))  # the references are needed for the gap (cached)
    done = {}
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        for group in (refs, names[len(refs):]):  # references first, so variants never race them for the same folder
            futs = {(n, s): pool.submit(run_one, n, s, args) for n in group for s in args.seeds}
            for (n, s), f in futs.items():
                done[n, s] = f.result()
                print(n, s, done[n, s], flush=True)
    results = {}
    for name in names:
        for seed in args.seeds:
            r = done[name, seed]
            if "g" in r:  # the pair's average: the fair single-number summary of a co-teaching run
                r["f+g"] = {k: (r["f"][k] + r["g"][k]) / 2 for k in r["f"] if k in r["g"]}
            results.setdefault(name, []).append(r)

    def vals(name, key, model):
        return [r[model][key] for r in results.get(name, []) if model in r and key in r[model]]

    def mean(name, key, model="f"):
        v = vals(name, key, model)
        return sum(v) / len(v) if v else float("nan")

    def spread(name, key, model="f"):
        v = vals(name, key, model)
        return (max(v) - min(v)) / 2 if len(v) > 1 else 0.0

    key = "metrics/mAP50-95(B)"
    lo, hi = mean("noisy", key), mean("clean", key)
    print(f"\n{args.cfg}, profile {args.profile}, seeds {args.seeds}, {args.epochs} epochs, imgsz {args.imgsz}")
    lo5, hi5 = mean("noisy", "last5"), mean("clean", "last5")
    paired = all(r in results for r in PAIRED)
    lo_p, hi_p = (mean("pair-plain", key, "f+g"), mean("clean-pair", key, "f+g")) if paired else (0.0, 0.0)
    print("| method | model | mAP50 | mAP50-95 (mean ± half-range) | gap closed (50-95) | mAP50-95, mean of the last "
          f"{LAST} epochs | gap closed (last {LAST}) |" + (" paired gap closed (f+g) |" if paired else "")
          + "\n|---|---|---|---|---|---|---|" + ("---|" if paired else ""))
    for name in results:
        for model in ("f", "g", "f+g"):
            if not vals(name, key, model):
                continue
            v, v5 = mean(name, key, model), mean(name, "last5", model)
            gap, gap5 = gap_closed(v, lo, hi), gap_closed(v5, lo5, hi5)
            print(f"| {name} | {model} | {mean(name, 'metrics/mAP50(B)', model):.3f} | {v:.3f} ± {spread(name, key, model):.3f} "
                  f"| {gap:+.0%} | {v5:.3f} | {gap5:+.0%} |" + (paired_gap(v, lo_p, hi_p, model) if paired else ""))
    cfg = "" if args.cfg == "yolov5n.yaml" else "_" + Path(args.cfg).stem
    out = ROOT / "benchmarks" / "out" / f"noisy_demo{cfg}_{args.profile}{'_' + args.tag if args.tag else ''}.json"
    out.write_text(json.dumps({"args": vars(args), "results": results}, indent=1))


if __name__ == "__main__":
    main()
