"""ignore_band benchmark: does leaving the teacher's sub-threshold boxes out of the background help (ignore_band.py)?

The demo has no real teacher, so each noise profile's train labels get *simulated* auto labels
(``demo.simulated_auto_labels``): a missed object is scored in U(0.05, 0.3) by the teacher with probability
``--missed-seen`` (else under 0.05), and ``--false-boxes`` boxes per image (Poisson mean) that match nothing are scored
in U(0.05, 0.3) too. ``ignore_band.write_band`` then writes the band at ``--conf`` as ignore sidecars, and each run
trains on the profile's labels with them. What the band gains depends on these assumptions, which this script
prints; the real teacher's share of missed objects in the band is a property of the teacher and the images.

Runs (names as in noisy_demo.py, each in its own process, cached in benchmarks/out/noisy_demo/ under the profile
name ``<profile>+band...``): ``noisy`` (plain training, the paper's Base) and ``defaults`` (the package's pair), each
with the band; ``--refs`` adds the same runs without it and plain training on clean labels, for the table's gap.
``--profiles clean-sim`` is the demo's images with every label kept (no noise): only false band boxes.

    python benchmarks/ignore_band.py --profiles miss-0.3 default clean-sim --seeds 0 1 2 --jobs 2 --refs
    python benchmarks/ignore_band.py --profiles miss-0.3 --seeds 0 1 2 --runs defaults --tag known \
        --extra --class-rates known  # an option of the pair with the band
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import noisy_demo as nd  # noqa: E402

KEY = "metrics/mAP50-95(B)"
CLEAN_SIM = "clean-sim"  # every label kept: the demo's clean labels through the same path as the noise profiles


def band_name(profile: str, args) -> str:
    return f"{profile}+band{args.conf:g}-seen{args.missed_seen:g}-false{args.false_boxes:g}"


def build(profile: str, args) -> str:
    """The yaml of ``profile``'s labels with simulated auto labels and their ignore band (built once)."""
    from yolov5_coteach.demo import make_demo, simulated_auto_labels
    from yolov5_coteach.ignore_band import write_band
    from yolov5_coteach.noise import NoiseRates

    datasets = ROOT / "benchmarks" / "out" / "datasets"
    if profile == CLEAN_SIM:
        import yaml

        from yolov5_coteach.demo import NAMES

        src = datasets / CLEAN_SIM
        make_demo(src, rates=NoiseRates(**nd._OFF))
        (src / "demo.yaml").write_text(yaml.safe_dump({"path": str(src), "train": "images/train",
                                                       "val": "images/val", "names": NAMES}))
    else:
        import yaml

        y = Path(nd.profile_yaml(profile, False))
        meta = yaml.safe_load(y.read_text())
        src = Path(meta["path"])
        if not src.is_absolute():  # data/demo.yaml: relative to Ultralytics' datasets_dir
            from ultralytics.utils import SETTINGS

            src = Path(SETTINGS["datasets_dir"]) / src / "demo"
    out = datasets / band_name(profile, args)
    if not (out / "ignore_band.json").is_file():
        simulated_auto_labels(src, out, seed=0, missed_seen=args.missed_seen, false_boxes=args.false_boxes)
        counts = write_band(out, args.conf)
        print(f"{out.name}: {counts['regions']} ignore regions in {counts['images_with_regions']} of "
              f"{counts['images']} train images", flush=True)
    return str(out / "data.yaml")


def band_audit(profile: str, args) -> list[dict]:
    """``ignore_band.audit_band`` against the profile's clean train labels (the demo's truth), at a few floors."""
    from yolov5_coteach.ignore_band import audit_band

    out = ROOT / "benchmarks" / "out" / "datasets" / band_name(profile, args)
    return audit_band(out, out / "clean" / "labels" / "train", sorted({0.05, args.conf, 0.2}))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--profiles", nargs="+", default=["miss-0.3", "default", CLEAN_SIM])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--conf", type=float, default=0.1, help="the band's floor (ignore_band.write_band)")
    p.add_argument("--missed-seen", type=float, default=0.6, help="share of missed objects the teacher scores in "
                                                                     "U(0.05, 0.3)")
    p.add_argument("--false-boxes", type=float, default=1.0, help="boxes per image scored U(0.05, 0.3) on nothing")
    p.add_argument("--runs", nargs="+", default=["noisy", "defaults"])
    p.add_argument("--refs", action="store_true", help="also the runs without the band and plain clean training")
    p.add_argument("--epochs", type=int, default=25)
    p.add_argument("--imgsz", type=int, default=128)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--tag", default="", help="name suffix of the pair runs (use with --extra)")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help="more train_coteach.py flags for the pair runs, with the band and without (noisy_demo.py's "
                        "references, Base and clean, take none); last on the line")
    args = p.parse_args()
    from concurrent.futures import ThreadPoolExecutor

    yamls = {band_name(pr, args): build(pr, args) for pr in args.profiles}
    plain_yaml = nd.profile_yaml

    def profile_yaml(profile, clean):  # the band's profiles by name; the others as noisy_demo has them
        if profile in yamls and not clean:
            return yamls[profile]
        if profile == CLEAN_SIM and not clean:
            return str(ROOT / "benchmarks" / "out" / "datasets" / CLEAN_SIM / "demo.yaml")
        return plain_yaml(profile, clean)

    nd.profile_yaml = profile_yaml
    jobs = []
    for pr in args.profiles:
        for name in args.runs:
            jobs += [(name, band_name(pr, args), s) for s in args.seeds]
            if args.refs:
                jobs += [(name, pr, s) for s in args.seeds]
    if args.refs:  # plain training on the clean labels: one folder per seed whatever the profile (noisy_demo.CLEAN)
        jobs += [("clean", "default", s) for s in args.seeds]
    jobs.sort(key=lambda j: j[2])  # seed by seed: a stopped benchmark has every profile of its first seeds

    def one(job):
        name, profile, seed = job
        a = argparse.Namespace(epochs=args.epochs, imgsz=args.imgsz, batch=args.batch, cfg="yolov5n.yaml",
                               profile=profile, force=False, threads=args.threads, workers=args.workers, tag=args.tag,
                               extra=args.extra, cached_only=False)
        m = nd.run_one(name, seed, a)
        f = m["f"][KEY] if "g" not in m else (m["f"][KEY] + m["g"][KEY]) / 2
        print(f"{name} {profile} seed {seed}: {f:.4f}", flush=True)
        return job, f

    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        res = dict(pool.map(one, jobs))
    print(f"\nsimulated teacher: {args.missed_seen:.0%} of missed objects scored U(0.05, 0.3), {args.false_boxes:g} "
          f"false boxes per image in U(0.05, 0.3); band at {args.conf:g}")
    for pr in args.profiles:
        audit = band_audit(pr, args)
        print(f"{pr}: {audit[0]['missed']} clean objects no label covers; band (floor: regions, on missed objects, "
              f"missed objects held) " + ", ".join(f"{r['conf']:g}: {r['regions']}, {r['on_missed']}, {r['in_band']}"
                                                      for r in audit))
        for name in args.runs:
            b = [res[name, band_name(pr, args), s] for s in args.seeds]
            line = f"  {name:9s} with the band " + " / ".join(f"{v:.3f}" for v in b)
            if args.refs:
                o = [res[name, pr, s] for s in args.seeds]
                line += "  without " + " / ".join(f"{v:.3f}" for v in o)
                line += f"  (mean {sum(b) / len(b) - sum(o) / len(o):+.4f})"
            print(line)
        if args.refs:
            print("  clean     " + " / ".join(f"{res['clean', 'default', s]:.3f}" for s in args.seeds))


if __name__ == "__main__":
    main()
