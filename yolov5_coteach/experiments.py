"""The paper's experiments as one command (issue 13): the main table, the three ablations, teacher vs student cost.

Given a dataset with ground truth (a converter's output) and a teacher checkpoint, the runner

1. labels the train split with the teacher twice (``label_dataset``): plain (pseudo + auto labels, and the
   teacher's own mAP on val with ``--eval``: the "OWLv2" row) and with TTA views (``--tta flip zoom``: the pseudo
   labels of *data distillation*);
2. trains every row of the table with the same model, epochs, image size and seeds, each run in its own process
   (``train_coteach.py``'s code path), every command appended to ``commands.sh``;
3. reads each run's final validation on the ground-truth val split (the labelled datasets link val with its ground
   truth) and writes ``table.md`` (the paper's layout, with its numbers beside ours when ``--paper`` names one of
   its datasets), ``table.csv`` and ``table.png``.

Finished runs are kept (``runs/<row>_s<seed>/metrics.json``): an interrupted runner resumes where it stopped.
``--preset demo`` runs the main table on the built-in demo without a teacher: pseudo labels are the demo's
noise-injected labels, auto labels come from ``demo.simulated_auto_labels`` (the scores a teacher would give, an
assumption documented there), and the two rows that need a real teacher (OWLv2 itself, data distillation's TTA
labels) are listed as not run.

    python -m yolov5_coteach.experiments --preset demo --out runs/experiments/demo
    python -m yolov5_coteach.experiments --data kitti_yolo/data.yaml --teacher owlv2-base --paper kitti \\
        --cfg yolov5m-anchor.yaml --epochs 300 --imgsz 640 --device 0 --out runs/experiments/kitti
    python -m yolov5_coteach.experiments ... --table lsel      # or unlabelled, gt-mix
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .noise import write_text_atomic

# the paper's reported numbers (../shared/method.md), mAP % on val: (@0.5, @0.5:0.95) per dataset
# the paper's co-teaching rows rank the raw l_sel, add no boxes, move no class and train on the labels as given (the
# package's defaults centre it on each class's median, mine boxes both models see, move a box's class where both name
# another and refine the labels within the run every 5 epochs, issues 12 and 15)
# the paper's training: Ultralytics' loss gains on the anchor-free head (the anchor head keeps the paper's either way)
# and no missed-object prior (the package's pairs believe 15 % of the objects missed, session 59)
PAPER_TRAINING = ["--box-gains", "ultralytics", "--miss-rate", "0"]
PAPER_METHOD = ["--select-balance", "none", "--mine-conf", "off", "--class-correct", "0", "--refine-every", "off",
                *PAPER_TRAINING]
PAPER_MAIN = {
    "OWLv2": {"kitti": (32.34, 16.52), "acdc": (18.82, 8.92), "bdd": (30.81, 15.86)},
    "Base": {"kitti": (31.12, 16.18), "acdc": (20.12, 9.27), "bdd": (32.14, 16.2)},
    "Soft distillation": {"kitti": (34.12, 17.21), "acdc": (21.75, 10.1), "bdd": (35.12, 16.9)},
    "Data distillation": {"kitti": (37.15, 18.51), "acdc": (25.41, 12.88), "bdd": (37.42, 17.61)},
    "Standard co-teaching": {"kitti": (39.35, 20.01), "acdc": (23.13, 11.96), "bdd": (36.86, 17.48)},
    "Per-object co-teaching": {"kitti": (46.61, 22.05), "acdc": (27.31, 14.28), "bdd": (43.21, 20.81)},
    "Base (ground truth)": {"kitti": (90.3, 68.5), "acdc": (29.57, 15.09), "bdd": (51.91, 28.24)},
}
PAPER_LSEL = {"box": 31.45, "cls": 4.5, "obj": 36.42, "box+cls": 46.61, "cls+obj": 34.16, "box+obj": 31.96,
              "box+cls+obj": 43.82}  # KITTI mAP@0.5
PAPER_UNLABELLED = {0.6: 38.34, 0.7: 39.49, 0.8: 41.98, 0.9: 44.2, 1.0: 46.61}
PAPER_GT_MIX = {0.0: 46.61, 0.05: 49.42, 0.1: 57.97, 0.15: 65.13, 0.2: 72.42, 0.25: 77.80}
TABLES = ("main", "lsel", "unlabelled", "gt-mix")


@dataclass
class Row:
    """One row of a table: which labels it trains on and with which ``train_coteach.py`` flags."""

    name: str
    labels: str  # teacher | pseudo | auto | tta | gt | mix
    flags: list[str] = field(default_factory=list)
    mix: tuple[float, float] | None = None  # (fraction of train images, share with ground truth)
    paper: tuple[float, float] | float | None = None  # the paper's number(s) for the --paper dataset

    @property
    def slug(self) -> str:
        """File-system name of the row."""
        return "".join(ch if ch.isalnum() else "_" for ch in self.name.lower()).strip("_")


def table_rows(table: str, paper: str | None = None) -> list[Row]:
    """The rows of ``table`` (``main``, ``lsel``, ``unlabelled``, ``gt-mix``), the paper's numbers attached."""
    pm = lambda name: PAPER_MAIN[name].get(paper) if paper else None  # noqa: E731
    if table == "main":
        return [
            Row("OWLv2", "teacher", paper=pm("OWLv2")),
            Row("Base", "pseudo", ["--mode", "none", *PAPER_TRAINING], paper=pm("Base")),
            Row("Soft distillation", "auto", ["--mode", "soft", *PAPER_TRAINING], paper=pm("Soft distillation")),
            Row("Data distillation", "tta", ["--mode", "none", *PAPER_TRAINING], paper=pm("Data distillation")),
            Row("Standard co-teaching", "pseudo", ["--mode", "per-image", *PAPER_METHOD], paper=pm("Standard co-teaching")),
            Row("Per-object co-teaching", "pseudo", ["--mode", "per-object", *PAPER_METHOD], paper=pm("Per-object co-teaching")),
            # beyond the paper: the package's defaults (class-median ranking, mining of missed objects, class correction,
            # the in-run refinement; issues 12, 15), plain training beside them with the same training settings
            Row("Base (package defaults)", "pseudo", ["--mode", "none"]),
            Row("Per-object co-teaching (package defaults)", "pseudo", ["--mode", "per-object"]),
            Row("Base (ground truth)", "gt", ["--mode", "none", *PAPER_TRAINING], paper=pm("Base (ground truth)")),
        ]
    kitti = paper == "kitti"
    if table == "lsel":
        return [Row(f"l_sel = {t}", "pseudo", ["--mode", "per-object", *PAPER_METHOD, "--select-loss", t],
                    paper=PAPER_LSEL[t] if kitti else None) for t in PAPER_LSEL]
    if table == "unlabelled":
        return [Row(f"{int(f * 100)} % unlabelled", "mix", ["--mode", "per-object", *PAPER_METHOD], mix=(f, 0.0),
                    paper=PAPER_UNLABELLED[f] if kitti else None) for f in PAPER_UNLABELLED]
    if table == "gt-mix":
        return [Row(f"{int(round((1 - g) * 100))} % pseudo / {int(round(g * 100))} % GT", "mix", ["--mode", "per-object", *PAPER_METHOD],
                    mix=(1.0, g), paper=PAPER_GT_MIX[g] if kitti else None) for g in PAPER_GT_MIX]
    raise ValueError(f"--table must be one of {TABLES}, got {table!r}")


def _run(cmd: list[str], log: Path, commands: Path, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run one step in its own process, appending its command to ``commands.sh`` and its output to ``log``."""
    with open(commands, "a") as fh:
        fh.write(shlex.join(cmd) + "\n")
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    write_text_atomic(log, res.stdout[-50000:] + res.stderr[-50000:])
    return res


def prepare_labels(args, out: Path) -> dict[str, str | None]:
    """Data yaml of each label source (``None``: not available in this setting, the row is listed as not run)."""
    commands = out / "commands.sh"
    if args.preset == "demo":
        from ultralytics.data.utils import check_det_dataset

        from .demo import simulated_auto_labels
        from .resources import find_config

        noisy = check_det_dataset(str(find_config("demo.yaml", "data")))  # generates the demo once
        root = Path(noisy["path"])
        if (root / "demo").is_dir() and not (root / "noise.json").is_file():
            root = root / "demo"  # the yaml's path is the dataset root; the generator writes under demo/
        auto, gt_root = out / "labels" / "demo_auto", out / "labels" / "demo_gt"
        if not (auto / "data.yaml").is_file():
            simulated_auto_labels(root, auto)
        if not (gt_root / "done").is_file():  # the clean twin as a ground-truth root (for the ablation mixes)
            from .demo import _link

            for split, lab_dir in (("train", root / "clean" / "labels" / "train"), ("val", root / "labels" / "val")):
                for im in sorted((root / "images" / split).glob("*.jpg")):
                    _link(im, gt_root / "images" / split / im.name)
                    lab = lab_dir / f"{im.stem}.txt"
                    write_text_atomic(gt_root / "labels" / split / lab.name, lab.read_text() if lab.exists() else "")
            write_text_atomic(gt_root / "done", "")
        return {"pseudo": str(find_config("demo.yaml", "data")), "auto": str(auto / "data.yaml"),
                "gt": str(find_config("demo_clean.yaml", "data")), "tta": None, "teacher": None,
                "gt_root": str(gt_root), "pseudo_root": str(root)}
    if not args.data or not args.teacher:
        raise SystemExit("experiments: --data (a dataset with ground truth) and --teacher are required "
                         "(or --preset demo)")
    srcs = {"gt": args.data, "teacher": None}
    for kind, extra in (("plain", ["--eval"]), ("tta", ["--tta", "flip", "zoom"])):
        dst = out / "labels" / kind
        cmd = [sys.executable, "-m", "yolov5_coteach.label_dataset", "--data", args.data, "--model", args.teacher,
               "--out", str(dst), "--device", args.device, *extra, *(["--offline"] if args.offline else [])]
        if not (dst / "data.yaml").is_file() or (kind == "plain" and not (dst / "eval.json").is_file()):
            res = _run(cmd, out / "logs" / f"label_{kind}.log", commands)
            if res.returncode or not (dst / "data.yaml").is_file():
                raise RuntimeError(f"labelling ({kind}) failed, see {out / 'logs' / f'label_{kind}.log'}")
        srcs["tta" if kind == "tta" else "pseudo"] = str(dst / "data.yaml")
    srcs["auto"] = srcs["pseudo"]
    srcs["teacher"] = str(out / "labels" / "plain" / "eval.json")
    import yaml

    gt = yaml.safe_load(Path(args.data).read_text())
    srcs["gt_root"] = str(Path(gt.get("path") or Path(args.data).parent))
    srcs["pseudo_root"] = str(out / "labels" / "plain")
    return srcs


def row_data(row: Row, srcs: dict, out: Path) -> str | None:
    """The data yaml a row trains on (mixes built on first use)."""
    if row.labels != "mix":
        return srcs.get(row.labels)
    from .convert.mix import make_mix

    frac, gt = row.mix
    dst = out / "labels" / f"mix_f{frac:g}_gt{gt:g}"
    if not (dst / "data.yaml").is_file():
        make_mix(srcs["pseudo_root"], srcs["gt_root"], dst, fraction=frac, gt_fraction=gt, seed=0)
    return str(dst / "data.yaml")


TRAIN_CODE = ("import json,sys; from yolov5_coteach.cli import get_args_parser, main, summary;"
              "t = main(get_args_parser().parse_args(sys.argv[1:])); print('@@' + json.dumps(summary(t)))")


def run_row(row: Row, seed: int, srcs: dict, args, out: Path) -> dict | None:
    """Train (or read the cached result of) one row and seed; ``None`` when its labels are not available."""
    if row.labels == "teacher":
        p = srcs.get("teacher")
        if not p or not Path(p).is_file():
            return None
        e = json.loads(Path(p).read_text())
        return {"f": {"metrics/mAP50(B)": e["mAP50"], "metrics/mAP50-95(B)": e["mAP50-95"]}, "seconds": 0.0}
    data = row_data(row, srcs, out)
    if data is None:
        return None
    run = out / "runs" / f"{row.slug}_s{seed}"
    done = run / "metrics.json"
    if done.is_file() and not args.force:
        return json.loads(done.read_text())
    cmd = [sys.executable, "-c", TRAIN_CODE, "--data", data, *row.flags, "--cfg", args.cfg, "--imgsz", str(args.imgsz),
           "--epochs", str(args.epochs), "--batch-size", str(args.batch), "--seed", str(seed), "--device", args.device,
           "--workers", str(args.workers), "--project", str(run.parent), "--name", run.name, "--exist-ok",
           *(["--no-plots"] if not args.plots else []), *(["--offline"] if args.offline else []),
           *(["--threads", str(args.threads)] if args.threads else []), *args.train_args]
    t0 = time.time()
    res = _run(cmd, out / "logs" / f"{row.slug}_s{seed}.log", out / "commands.sh")
    line = [x for x in res.stdout.splitlines() if x.startswith("@@")]
    if res.returncode or not line:
        raise RuntimeError(f"{row.name} (seed {seed}) failed, see {out / 'logs' / f'{row.slug}_s{seed}.log'}")
    s = json.loads(line[-1][2:])
    keys = ("metrics/mAP50(B)", "metrics/mAP50-95(B)")
    m = {r: {k: float(s[r][k]) for k in keys} for r in ("f", "g") if r in s}
    m["seconds"] = round(time.time() - t0, 1)
    write_text_atomic(done, json.dumps(m))
    return m


def summarise(rows: list[Row], results: dict, seeds: list[int]) -> list[dict]:
    """Per row: mean and half-range over seeds of model f's mAP50 / mAP50-95 (in %), g's mean, wall time."""
    out = []
    for row in rows:
        rs = [results[row.slug, s] for s in seeds if results.get((row.slug, s)) is not None]
        rec = {"row": row.name, "labels": row.labels, "runs": len(rs), "paper": row.paper}
        for key, short in (("metrics/mAP50(B)", "map50"), ("metrics/mAP50-95(B)", "map")):
            v = [100 * r["f"][key] for r in rs]
            g = [100 * r["g"][key] for r in rs if "g" in r]
            rec[short] = sum(v) / len(v) if v else None
            rec[short + "_spread"] = (max(v) - min(v)) / 2 if len(v) > 1 else 0.0
            rec[short + "_g"] = sum(g) / len(g) if g else None
        rec["minutes"] = round(sum(r.get("seconds", 0.0) for r in rs) / 60, 1)
        out.append(rec)
    return out


def write_tables(summary: list[dict], table: str, args, out: Path) -> None:
    """``table.md``, ``table.csv`` and ``table.png`` (bars of mAP@0.5, ours beside the paper's)."""
    tag = "" if table == "main" else f"_{table}"
    paper = f" | paper ({args.paper}) @0.5 | paper @.5:.95" if args.paper else ""
    lines = [f"# {table} table: {args.cfg}, {args.epochs} epochs, imgsz {args.imgsz}, seeds {args.seeds}",
             "", "mAP in % on the ground-truth val split (model f, best.pt; ± half-range over seeds).", "",
             f"| row | labels | mAP@0.5 | mAP@.5:.95{paper} | minutes |", "|---|---|---|---|" + ("---|---|" if paper else "") + "---|"]
    for r in summary:
        ours = ("not run (needs a real teacher)" if r["runs"] == 0 else
                f"{r['map50']:.2f} ± {r['map50_spread']:.2f} | {r['map']:.2f} ± {r['map_spread']:.2f}")
        if r["runs"] == 0:
            ours += " | –"
        pp = ""
        if args.paper:
            p = r["paper"]
            pp = " | " + (f"{p[0]} | {p[1]}" if isinstance(p, tuple) else f"{p} | –" if p is not None else "– | –")
        lines.append(f"| {r['row']} | {r['labels']} | {ours}{pp} | {r['minutes']} |")
    write_text_atomic(out / f"table{tag}.md", "\n".join(lines) + "\n")
    tmp = out / f".table{tag}.csv.tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(summary[0]))
        w.writeheader()
        w.writerows(summary)
    tmp.replace(out / f"table{tag}.csv")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib comes with ultralytics
        return
    names = [r["row"] for r in summary]
    fig, ax = plt.subplots(figsize=(1.2 * len(names) + 2, 4))
    xs = range(len(names))
    ax.bar([x - 0.2 for x in xs], [r["map50"] or 0 for r in summary], 0.4, label="ours mAP@0.5")
    if args.paper:
        pv = [r["paper"][0] if isinstance(r["paper"], tuple) else (r["paper"] or 0) for r in summary]
        ax.bar([x + 0.2 for x in xs], pv, 0.4, label=f"paper ({args.paper})")
    ax.set_xticks(list(xs), names, rotation=25, ha="right")
    ax.set_ylabel("mAP@0.5 (%)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f".table{tag}.tmp.png", dpi=110)
    plt.close(fig)
    (out / f".table{tag}.tmp.png").replace(out / f"table{tag}.png")


def cost_table(args, out: Path, results: dict) -> Path:
    """Teacher vs student on this device: ms/image, parameters, and peak memory (CUDA only), as the paper's Table."""
    import torch

    from .compat import DetectionModel

    dev = torch.device("cuda:0" if str(args.device) not in ("cpu",) and torch.cuda.is_available() else "cpu")
    rows = []

    def timed(fn, n):
        fn()  # warm-up
        if dev.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        ms = (time.perf_counter() - t0) / n * 1000
        peak = torch.cuda.max_memory_allocated() / 2**20 if dev.type == "cuda" else None
        return ms, peak

    from .anchor.head import AnchorDetectionModel, is_anchor_cfg

    cls = AnchorDetectionModel if is_anchor_cfg(args.cfg) else DetectionModel
    student = cls(args.cfg, nc=3, verbose=False).to(dev).eval()
    x = torch.rand(1, 3, args.imgsz, args.imgsz, device=dev)
    with torch.no_grad():
        ms, peak = timed(lambda: student(x), args.cost_images)
    rows.append(("YOLO student (" + Path(args.cfg).stem + ")", ms, sum(p.numel() for p in student.parameters()), peak))
    if args.teacher:
        import numpy as np

        from .labeller import LabellerConfig, OwlLabeller

        lab = OwlLabeller(LabellerConfig(model=args.teacher, prompts={0: ["a car"], 1: ["a person"], 2: ["a sign"]}),
                          {0: "car", 1: "person", 2: "sign"}, str(dev))
        im = (np.random.default_rng(0).random((args.imgsz, args.imgsz, 3)) * 255).astype("uint8")
        ms, peak = timed(lambda: lab.label([im]), max(1, args.cost_images // 10))
        rows.append((f"teacher ({Path(args.teacher).name})", ms, sum(p.numel() for p in lab.teacher.model.parameters()), peak))
    lines = [f"# Teacher vs student on {dev} ({args.imgsz} px input, batch 1)", "",
             "| model | ms / image | parameters (M) | peak memory (MiB) |", "|---|---|---|---|"]
    for name, ms, n, peak in rows:
        lines.append(f"| {name} | {ms:.2f} | {n / 1e6:.2f} | {'n/a on CPU' if peak is None else f'{peak:.1f}'} |")
    p = out / "cost.md"
    write_text_atomic(p, "\n".join(lines) + "\n")
    return p


def get_args_parser() -> argparse.ArgumentParser:
    """Arguments of ``python -m yolov5_coteach.experiments``."""
    p = argparse.ArgumentParser(description="Run the paper's tables (baselines, co-teaching, ablations).")
    p.add_argument("--preset", choices=("demo",), default=None, help="demo: the built-in demo, no teacher needed")
    p.add_argument("--data", default=None, help="dataset with ground truth (a converter's data.yaml)")
    p.add_argument("--teacher", default=None, help="teacher checkpoint directory (OWLv2) for labelling")
    p.add_argument("--paper", choices=("kitti", "acdc", "bdd"), default=None, help="print the paper's numbers beside")
    p.add_argument("--table", choices=TABLES, default="main")
    p.add_argument("--rows", nargs="*", default=None, help="only these rows (by name or slug)")
    p.add_argument("--out", default="runs/experiments/exp")
    p.add_argument("--cfg", default=None, help="model (default: yolov5n.yaml for the demo, yolov5m-anchor.yaml else)")
    p.add_argument("--epochs", type=int, default=None, help="default: 25 for the demo, 300 else (the paper)")
    p.add_argument("--imgsz", type=int, default=None, help="default: 128 for the demo, 640 else")
    p.add_argument("--batch", type=int, default=None, help="default: 32 for the demo, 16 else")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--plots", action="store_true", help="keep Ultralytics' plots (needs a local font)")
    p.add_argument("--offline", action="store_true", help="no downloads (each step's process only)")
    p.add_argument("--force", action="store_true", help="retrain finished rows")
    p.add_argument("--cost", action="store_true", help="also write cost.md: teacher vs student latency and size")
    p.add_argument("--cost-images", type=int, default=50)
    p.add_argument("--train-args", nargs=argparse.REMAINDER, default=[],
                   help="more train_coteach.py flags for every row (last on the line), e.g. --set fraction=0.25")
    return p


def main(args: argparse.Namespace) -> dict:
    """Run one table; returns its summary rows."""
    demo = args.preset == "demo"
    args.cfg = args.cfg or ("yolov5n.yaml" if demo else "yolov5m-anchor.yaml")
    args.epochs = args.epochs or (25 if demo else 300)
    args.imgsz = args.imgsz or (128 if demo else 640)
    args.batch = args.batch or (32 if demo else 16)
    out = Path(args.out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    rows = table_rows(args.table, args.paper)
    if args.rows:
        rows = [r for r in rows if r.name in args.rows or r.slug in args.rows]
    srcs = prepare_labels(args, out)
    results = {}
    from tqdm import tqdm

    todo = [(r, s) for r in rows for s in (args.seeds if r.labels != "teacher" else args.seeds[:1])]
    for row, seed in tqdm(todo, desc=f"{args.table} table", unit="run"):
        try:
            results[row.slug, seed] = run_row(row, seed, srcs, args, out)
        except RuntimeError as e:  # one failed row is reported; the others still run
            print(f"WARNING {e}", flush=True)
            results[row.slug, seed] = None
    summary = summarise(rows, results, args.seeds)
    write_tables(summary, args.table, args, out)
    if args.cost:
        cost_table(args, out, results)
    print((out / ("table.md" if args.table == "main" else f"table_{args.table}.md")).read_text())
    return {"summary": summary, "out": str(out)}


if __name__ == "__main__":
    a = get_args_parser().parse_args()
    if a.offline:
        from .offline import offline_env

        offline_env()
    from .console import run

    run(main, a)
