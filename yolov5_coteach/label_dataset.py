"""``label_owlv2.py``: label a YOLO dataset (or a folder of images) with OWLv2 into a ready-to-train dataset.

Output root (``--out``):

- ``images/train/...`` links to the source train images; ``labels/train/...`` OWLv2 pseudo labels (YOLO txt; an
  empty file for an image without boxes); ``auto_labels/train/....npz`` scored auto labels (``labeller.py``);
- ``images/{val,test}`` linked with their **ground-truth** labels copied, so evaluation stays honest, and their ignore
  regions (``ignore/{val,test}/``: KITTI DontCare, crowds; ``ignore_regions.py``) with them, so it is scored as on
  the source dataset;
- with ``--ignore-conf C``, the *ignore band* (``ignore_band.py``): auto labels scored at least C that no pseudo
  label covers, written as ``ignore_band/train/`` sidecars, so what the teacher half-saw is not taught as background;
- ``data.yaml`` (names, prompts) for ``train_coteach.py --data``; ``manifest.json`` (model, prompts, thresholds,
  TTA, versions, counts). A re-run with other settings refuses to mix labels unless ``--overwrite``.

Interrupted runs resume (finished images are skipped), every file is written atomically, corrupt images are
reported and counted (``corrupt.txt``), ``--shard i/n`` splits the image list without overlap.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
import yaml

from .labeller import (
    DEFAULT_MODEL,
    IMG_EXTS,
    LabellerConfig,
    OwlLabeller,
    class_prompts,
    save_npz_atomic,
    select_pseudo,
    settings_hash,
    to_yolo_lines,
)
from .ignore_band import band_floor, write_band
from .ignore_regions import ignore_path_of
from .noise import write_text_atomic


def list_images(src) -> tuple[list[Path], Path | None]:
    """Image files of an Ultralytics split entry (folder, list file or list), sorted; and the root output names are
    taken relative to (the folder, or the common folder of all images)."""
    items = src if isinstance(src, (list, tuple)) else [src]
    files, dirs = [], []
    for it in items:
        p = Path(it)
        if p.is_dir():
            dirs.append(p.resolve())
            files += [f.resolve() for f in p.rglob("*") if f.suffix.lower() in IMG_EXTS]
        elif p.is_file() and p.suffix == ".txt":
            for line in p.read_text().splitlines():
                if line.strip():
                    q = Path(line.strip())
                    files.append(q if q.is_absolute() else (p.parent / q).resolve())
        elif p.is_file():
            files.append(p.resolve())
        else:
            raise FileNotFoundError(f"image source not found: {p}")
    files = sorted(set(files))
    if len(items) == 1 and dirs:
        return files, dirs[0]  # one folder: names relative to it, as before
    # several folders or a list file: names relative to the common folder of everything, so two images with the
    # same file name in different folders keep different, stable output names
    root = Path(os.path.commonpath([str(d) for d in dirs] + [str(f.parent) for f in files])) if files else None
    return files, root


def rel_name(f: Path, root: Path | None) -> Path:
    """Path of an image inside the output split (sub-folders of a split folder are kept)."""
    if root is not None:
        try:
            return f.relative_to(root)
        except ValueError:
            pass
    return Path(f.name)


def label_path_of(img: Path) -> Path:
    """Ultralytics' image -> label path rule (last ``/images/`` -> ``/labels/``, suffix .txt)."""
    s = str(img)
    a, b = f"{os.sep}images{os.sep}", f"{os.sep}labels{os.sep}"
    return Path(b.join(s.rsplit(a, 1)) if a in s else s).with_suffix(".txt")


def parse_shard(s: str | None) -> tuple[int, int]:
    """``"i/n"`` -> (i, n) with 0 <= i < n."""
    if not s:
        return 0, 1
    try:
        i, n = (int(x) for x in s.split("/"))
    except ValueError as e:
        raise ValueError(f"--shard must look like i/n, got {s!r}") from e
    if not 0 <= i < n:
        raise ValueError(f"--shard i/n needs 0 <= i < n, got {s!r}")
    return i, n


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    os.symlink(src.resolve(), dst)


class ImageFiles(torch.utils.data.Dataset):
    """Decode images in DataLoader workers; a corrupt file yields ``None`` and its error, never an exception."""

    def __init__(self, files: list[Path]):
        """Store the file list."""
        self.files = files

    def __len__(self):
        """Number of files."""
        return len(self.files)

    def __getitem__(self, i):
        """(index, RGB uint8 array or None, error message)."""
        import cv2

        try:
            im = cv2.imread(str(self.files[i]))  # applies EXIF orientation, as Ultralytics' loader
            if im is None:
                return i, None, "unreadable image"
            return i, np.ascontiguousarray(im[..., ::-1]), ""
        except Exception as e:  # noqa: BLE001 - any decoder failure is a corrupt image
            return i, None, f"{type(e).__name__}: {e}"


def resolve_source(args) -> tuple[dict, dict[str, list[Path]], dict[str, Path | None]]:
    """Names, prompts and image lists per split from ``--data`` or ``--source``/``--names``."""
    if args.data:
        from ultralytics.data.utils import check_det_dataset

        from .resources import resolve_config

        path = resolve_config(args.data, "data")
        raw = yaml.safe_load(Path(path).read_text()) or {} if Path(path).is_file() else {}
        data = check_det_dataset(path)
        names = {int(k): v for k, v in data["names"].items()}
        splits, roots = {}, {}
        for s in ("train", "val", "test"):
            if data.get(s):
                splits[s], roots[s] = list_images(data[s])
        return {"names": names, "prompts": raw.get("prompts")}, splits, roots
    if not args.source or not args.names:
        raise ValueError("give --data DATA.yaml, or --source DIR with --names a,b,c")
    names = dict(enumerate(n.strip() for n in args.names.split(",")))
    files, root = list_images(args.source)
    return {"names": names, "prompts": None}, {"train": files}, {"train": root}


def manifest_name(shard_i: int, shard_n: int) -> str:
    """``manifest.json`` for an unsharded run; ``manifest.shard-I-of-N.json`` per shard (``--merge`` joins them)."""
    return "manifest.json" if shard_n == 1 else f"manifest.shard-{shard_i}-of-{shard_n}.json"


def merge_manifests(out: str | Path) -> dict:
    """Join the per-shard manifests of ``out`` into ``manifest.json`` (counts summed); refuses mixed settings.

    Returns:
        (dict): The merged manifest, with ``shards`` (which were found) and ``missing_shards``.
    """
    out = Path(out)
    parts = sorted(out.glob("manifest.shard-*-of-*.json"))
    if not parts:
        raise FileNotFoundError(f"{out}: no manifest.shard-*-of-*.json to merge")
    ms = [json.loads(p.read_text()) for p in parts]
    hashes = {m["settings_hash"] for m in ms}
    ns = {int(p.stem.rsplit("-of-", 1)[1]) for p in parts}
    if len(hashes) > 1 or len(ns) > 1:
        raise ValueError(f"{out}: shard manifests disagree (settings {sorted(hashes)}, shard counts {sorted(ns)})")
    n = ns.pop()
    got = sorted(int(p.stem.split("shard-")[1].split("-of-")[0]) for p in parts)
    merged = dict(ms[0])
    merged["counts"] = {k: sum(m["counts"].get(k, 0) for m in ms) for k in ms[0]["counts"]}
    merged["shards"], merged["missing_shards"] = got, [i for i in range(n) if i not in got]
    corrupt = "".join(p.read_text() for p in sorted(out.glob("corrupt.shard-*-of-*.txt")))
    if corrupt:
        write_text_atomic(out / "corrupt.txt", corrupt)
    write_text_atomic(out / "manifest.json", json.dumps(merged, indent=1))
    return merged


def check_manifest(out: Path, key: dict, overwrite: bool) -> None:
    """Refuse to mix labels made with other settings (or wipe them with ``overwrite``); shard manifests count too."""
    for m in [out / "manifest.json", *sorted(out.glob("manifest.shard-*-of-*.json"))]:
        if m.exists():
            _check_one_manifest(out, m, key, overwrite)


def _check_one_manifest(out: Path, m: Path, key: dict, overwrite: bool) -> None:
    old = json.loads(m.read_text()).get("settings", {})
    if old == key:
        return
    if not overwrite:
        diff = sorted(k for k in set(old) | set(key) if old.get(k) != key.get(k))
        raise RuntimeError(f"{out} holds labels made with other settings ({', '.join(diff)} differ): "
                           f"pass --overwrite to relabel everything, or choose another --out")
    for sub in ("labels/train", "auto_labels/train"):
        shutil.rmtree(out / sub, ignore_errors=True)
    m.unlink()


def label_dataset(args) -> dict:
    """Run the labeller over the train split (and ``--eval`` val), write the dataset; return counts."""
    from tqdm import tqdm

    meta, splits, roots = resolve_source(args)
    names = meta["names"]
    prompts = class_prompts(names, meta["prompts"])
    cfg = LabellerConfig(model=args.model, prompts=prompts, conf=args.conf, iou=args.iou, topk=args.topk,
                         aggregate=args.aggregate, tta=tuple(args.tta), fuse=args.fuse, quantize=args.quantize,
                         dtype=args.dtype, skip_padding=args.skip_padding,
                         agnostic_iou=None if args.agnostic_iou >= 1.0 else args.agnostic_iou)
    key = cfg.key()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dist_rank, world = distributed_rank()
    if dist_rank == 0:
        check_manifest(out, key, args.overwrite)
    _barrier(world)
    shard_i, shard_n = parse_shard(args.shard)
    if world > 1:  # torchrun: each rank one slice; with --shard i/n too (several nodes), slice i*world + rank of n*world
        shard_i, shard_n = shard_i * world + dist_rank, shard_n * world
        device = args.device
        if str(device).startswith("cuda") and ":" not in str(device):
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', dist_rank))}"
        args.device = device
    # val/test: linked with ground truth (never pseudo labels)
    for s in ("val", "test"):
        for f in splits.get(s, []) if shard_i == 0 else []:
            rel = rel_name(f, roots[s])
            _link(f, out / "images" / s / rel)
            gt = label_path_of(f)
            if gt.exists():
                write_text_atomic(out / "labels" / s / rel.with_suffix(".txt"), gt.read_text())
            side = ignore_path_of(f)  # the ground truth's ignore regions, which evaluation honours
            if side.is_file():
                write_text_atomic(out / "ignore" / s / rel.with_suffix(".txt"), side.read_text())
    files = splits["train"][shard_i::shard_n]
    todo = []
    for f in files:
        rel = rel_name(f, roots["train"])
        lab = out / "labels" / "train" / rel.with_suffix(".txt")
        auto = out / "auto_labels" / "train" / rel.with_suffix(".npz")
        if args.overwrite or not (lab.exists() and auto.exists()):
            todo.append((f, rel, lab, auto))
    counts = {"images": len(files), "skipped_done": len(files) - len(todo), "labelled": 0, "boxes": 0, "corrupt": 0}
    manifest = out / manifest_name(shard_i, shard_n)
    write_text_atomic(manifest, json.dumps(_manifest(key, names, counts), indent=1))
    corrupt = []
    lab_model = OwlLabeller(cfg, names, args.device, compile=args.compile) if todo else None
    loader = torch.utils.data.DataLoader(ImageFiles([t[0] for t in todo]), batch_size=args.batch_size,
                                         num_workers=args.workers, collate_fn=list)
    bar = tqdm(loader, total=len(loader), desc="OWLv2 labelling", unit="batch", disable=not todo)
    for batch in bar:
        good = [(i, im) for i, im, err in batch if im is not None]
        for i, im, err in batch:
            if im is None:
                corrupt.append(f"{todo[i][0]}: {err}")
        res = label_with_oom_retry(lab_model, [im for _, im in good], args) if good else []
        for (i, im), r in zip(good, res):
            f, rel, lab, auto = todo[i]
            h, w = im.shape[:2]
            save_npz_atomic(auto, **r["auto"])
            write_text_atomic(lab, to_yolo_lines(r["boxes"], r["classes"], w, h))  # label last: marks 'done'
            _link(f, out / "images" / "train" / rel)
            counts["labelled"] += 1
            counts["boxes"] += len(r["classes"])
        n = bar.format_dict.get("elapsed") or 0
        bar.set_postfix(img_s=f"{counts['labelled'] / n:.2f}" if n else "-", corrupt=len(corrupt))
    counts["corrupt"] = len(corrupt)
    if corrupt:
        name = "corrupt.txt" if shard_n == 1 else f"corrupt.shard-{shard_i}-of-{shard_n}.txt"
        write_text_atomic(out / name, "\n".join(corrupt) + "\n")
        for c in corrupt[:20]:
            print(f"WARNING corrupt image skipped: {c}", file=sys.stderr)
    data = {"path": str(out.resolve()), "train": "images/train",
            "val": "images/val" if splits.get("val") else "images/train",
            **({"test": "images/test"} if splits.get("test") else {}), "names": names,
            "prompts": {c: p for c, p in prompts.items()}}
    write_text_atomic(out / "data.yaml", yaml.safe_dump(data, sort_keys=False))
    write_text_atomic(manifest, json.dumps(_manifest(key, names, counts), indent=1))
    if world > 1:  # rank 0 joins the ranks' manifests once every rank has finished
        _barrier(world)
        if dist_rank == 0:
            counts = merge_manifests(out)["counts"]
    if args.ignore_conf is not None and dist_rank == 0:
        if args.shard is None:  # every train image is labelled now (shards: after --merge)
            counts["ignore_band"] = write_band(out, args.ignore_conf)
    if args.eval and splits.get("val") and dist_rank == 0:
        counts["eval"] = evaluate_owlv2(lab_model or OwlLabeller(cfg, names, args.device), splits["val"], names, args)
        write_text_atomic(out / "eval.json", json.dumps(counts["eval"], indent=1))
    return counts


def distributed_rank() -> tuple[int, int]:
    """(rank, world size) under torchrun (``RANK``/``WORLD_SIZE``), initialising the process group once; (0, 1) else."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), dist.get_world_size()


def _barrier(world: int) -> None:
    if world > 1:
        import torch.distributed as dist

        dist.barrier()


def label_with_oom_retry(lab_model, images: list, args) -> list:
    """Label a batch; on CUDA out-of-memory halve ``args.batch_size`` (kept for the rest of the run) and go on."""
    while True:
        try:
            return lab_model.label(images, args.batch_size)
        except torch.cuda.OutOfMemoryError:
            if args.batch_size <= 1:
                raise
            args.batch_size = max(1, args.batch_size // 2)
            torch.cuda.empty_cache()
            print(f"WARNING CUDA out of memory: batch size halved to {args.batch_size}", file=sys.stderr)


def _manifest(key, names, counts) -> dict:
    import transformers

    from . import __name__ as pkg

    return {"settings": key, "settings_hash": settings_hash(key), "names": names, "counts": counts,
            "versions": {"transformers": transformers.__version__, "torch": torch.__version__, "package": pkg}}


def evaluate_owlv2(lab: OwlLabeller, files: list[Path], names: dict, args) -> dict:
    """OWLv2 as a detector on ``files`` (the paper's "OWLv2" row): mAP50 and mAP50-95 with Ultralytics' metrics."""
    import cv2
    from types import SimpleNamespace

    from ultralytics.engine.validator import BaseValidator
    from ultralytics.utils.metrics import DetMetrics, box_iou

    from .noise import read_label_file

    iouv = torch.linspace(0.5, 0.95, 10)
    matcher = SimpleNamespace(iouv=iouv)
    metrics = DetMetrics(names=names)
    stats = {"tp": [], "conf": [], "pred_cls": [], "target_cls": [], "target_img": []}
    for s in range(0, len(files), args.batch_size):
        chunk = files[s:s + args.batch_size]
        ims = [cv2.imread(str(f)) for f in chunk]
        ok = [(f, im[..., ::-1]) for f, im in zip(chunk, ims) if im is not None]
        raw = lab.predict_raw([im for _, im in ok])
        for (f, im), (b, sc, _) in zip(ok, raw):
            h, w = im.shape[:2]
            # a detector's standard evaluation: class-wise NMS only
            pb, ps, pc = select_pseudo(b, sc, torch.full((len(names),), 0.001), lab.cfg.iou, agnostic_iou=None)
            pb, ps, pc = pb[:300], ps[:300], pc[:300]
            gt, _ = read_label_file(label_path_of(f)) if label_path_of(f).exists() else ([], [])
            tcls = torch.tensor([g[0] for g in gt], dtype=torch.long)
            tb = torch.tensor([[(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h]
                               for _, cx, cy, bw, bh in gt]).view(-1, 4)
            if len(pc) and len(tcls):
                tp = BaseValidator.match_predictions(matcher, pc, tcls, box_iou(tb, pb))
            else:
                tp = torch.zeros(len(pc), len(iouv), dtype=torch.bool)
            stats["tp"].append(tp.numpy())
            stats["conf"].append(ps.numpy())
            stats["pred_cls"].append(pc.numpy())
            stats["target_cls"].append(tcls.numpy())
            stats["target_img"].append(np.unique(tcls.numpy()))
    for k, v in stats.items():
        metrics.stats[k] = v
    metrics.process()
    return {"images": len(files), "mAP50": float(metrics.box.map50), "mAP50-95": float(metrics.box.map),
            "precision": float(metrics.box.mp), "recall": float(metrics.box.mr)}


def get_args_parser() -> argparse.ArgumentParser:
    """Arguments of ``label_owlv2.py``."""
    p = argparse.ArgumentParser(description="Label images with OWLv2 into a YOLO dataset of pseudo labels.")
    p.add_argument("--data", default=None,
                   help="data yaml, a path or a built-in name such as kitti.yaml (names; optional prompts: {class: [text]})")
    p.add_argument("--source", default=None, help="folder of images (with --names) instead of --data")
    p.add_argument("--names", default=None, help="comma-separated class names for --source")
    p.add_argument("--model", default=DEFAULT_MODEL, help="local checkpoint directory or hub id")
    p.add_argument("--out", required=True, help="root of the new dataset")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers decoding images")
    p.add_argument("--conf", type=float, nargs="+", default=[0.3], help="confidence threshold, one or one per class")
    p.add_argument("--iou", type=float, default=0.5, help="NMS IoU")
    p.add_argument("--topk", type=int, default=300, help="auto labels kept per image")
    p.add_argument("--aggregate", choices=("max", "mean"), default="max", help="over a class's prompts")
    p.add_argument("--tta", nargs="*", default=[], choices=("flip", "zoom"), help="data distillation views")
    p.add_argument("--fuse", choices=("nms", "wbf"), default="nms", help="how TTA views' boxes are merged")
    p.add_argument("--dtype", choices=("auto", "fp32", "fp16", "bf16"), default="auto")
    p.add_argument("--quantize", choices=("none", "int8"), default="none", help="int8: CPU fast mode")
    p.add_argument("--compile", action="store_true", help="torch.compile the vision tower")
    p.add_argument("--shard", default=None, help="i/n: label the i-th of n disjoint shards")
    p.add_argument("--overwrite", action="store_true", help="relabel everything (settings changed)")
    p.add_argument("--skip-padding", action="store_true",
                   help="run the vision tower on the image's patch rows/columns only (wide frames: several times "
                        "faster; exact for square images, approximate otherwise: measure with --eval both ways)")
    p.add_argument("--merge", action="store_true",
                   help="only join the per-shard manifests of --out into manifest.json (after all --shard runs)")
    p.add_argument("--agnostic-iou", type=float, default=0.7,
                   help="one label per object: boxes of different classes overlapping above this IoU keep only the "
                        "best (1.0 turns it off)")
    p.add_argument("--ignore-conf", type=band_floor, default=None,
                   help="the ignore band: auto labels scored at least this that no pseudo label "
                        "covers become ignore regions, not taught as background (e.g. 0.1; with --shard: give it "
                        "to --merge); off by default")
    p.add_argument("--eval", action="store_true", help="also evaluate OWLv2 as a detector on val (eval.json)")
    p.add_argument("--offline", action="store_true",
                   help="local checkpoints only, no downloads (HF_HUB_OFFLINE=1, YOLO_OFFLINE=1 for this process)")
    return p


def main(args: argparse.Namespace) -> dict:
    """Label and print the counts (or, with ``--merge``, join the shard manifests)."""
    if args.merge:
        merged = merge_manifests(args.out)
        if args.ignore_conf is not None:
            if merged["missing_shards"]:
                raise RuntimeError(f"--ignore-conf with --merge: shards {merged['missing_shards']} are missing; "
                                   f"label them first (the band needs every train image's pseudo labels)")
            merged["ignore_band"] = write_band(args.out, args.ignore_conf)
        print(json.dumps({"counts": merged["counts"], "missing_shards": merged["missing_shards"],
                          **({"ignore_band": merged["ignore_band"]} if "ignore_band" in merged else {})}))
        return merged
    counts = label_dataset(args)
    print(json.dumps(counts))
    return counts


def cli(argv=None):
    """Console-script entry point (``--offline`` is applied before Ultralytics or transformers is imported)."""
    args = get_args_parser().parse_args(argv)
    if args.offline:
        from .offline import offline_env

        offline_env()
    main(args)


if __name__ == "__main__":
    from .console import run

    run(cli)
