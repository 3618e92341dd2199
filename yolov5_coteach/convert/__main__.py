"""``python -m yolov5_coteach.convert {kitti,kitti-yolo,bdd100k,acdc,coco,mix,noise-report} ...``"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def get_args_parser() -> argparse.ArgumentParser:
    """Sub-command parsers."""
    p = argparse.ArgumentParser(prog="python -m yolov5_coteach.convert", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("kitti", "bdd100k", "acdc", "coco"):
        s = sub.add_parser(name, help=f"{name} -> YOLO dataset")
        s.add_argument("--src", required=name != "bdd100k", help="dataset root in its native layout")
        s.add_argument("--out", required=True, help="output YOLO dataset root")
        s.add_argument("--copy", action="store_true", help="copy images instead of linking them")
        if name == "kitti":
            s.add_argument("--val-fraction", type=float, default=0.2, help="share of images in val (paper 80:20)")
            s.add_argument("--seed", type=int, default=0)
        if name == "bdd100k":
            s.add_argument("--images", default=None, help="root of the images archive (if apart from the labels)")
            s.add_argument("--labels", default=None, help="root of the labels archive (if apart from the images)")
        if name == "acdc":
            s.add_argument("--with-ref", action="store_true", help="also the clear-weather reference images, as "
                                                                   "their own splits train_ref / val_ref")
        if name == "coco":
            s.add_argument("--train-json", required=True)
            s.add_argument("--val-json", required=True)
            s.add_argument("--dataset", default=None, help="project data yaml giving class order (kitti, acdc, ...)")
    k = sub.add_parser("kitti-yolo", help="Ultralytics' KITTI (kitti.zip, YOLO format, 8 classes) -> the paper's 7")
    k.add_argument("--src", required=True, help="kitti.zip or the folder it unpacks to")
    k.add_argument("--out", required=True, help="output YOLO dataset root")
    k.add_argument("--copy", action="store_true", help="copy images instead of linking them")
    m = sub.add_parser("mix", help="ablation mixes: a share of train images, a share with ground truth")
    m.add_argument("--pseudo", required=True, help="YOLO dataset root whose train labels are pseudo labels")
    m.add_argument("--gt", required=True, help="YOLO dataset root with ground truth for the same images")
    m.add_argument("--out", required=True)
    m.add_argument("--fraction", type=float, default=1.0, help="share of unlabelled train images kept (0.6 ... 1.0)")
    m.add_argument("--gt-fraction", type=float, default=0.0, help="share of train images with ground truth (0 ... 0.25)")
    m.add_argument("--seed", type=int, default=0)
    r = sub.add_parser("noise-report", help="pseudo-label noise vs ground truth, and a suggested --noise-rate")
    r.add_argument("--pseudo", required=True, help="folder of pseudo label .txt files")
    r.add_argument("--gt", required=True, help="folder of ground-truth .txt files")
    r.add_argument("--json", default=None)
    return p


def main(args: argparse.Namespace):
    """Run one sub-command and print its summary."""
    if args.cmd == "mix":
        from .mix import make_mix

        y = make_mix(args.pseudo, args.gt, args.out, args.fraction, args.gt_fraction, args.seed)
        print(f"wrote {y}")
        return y
    if args.cmd == "noise-report":
        from ..noise_report import main as report

        return report(args)
    if args.cmd == "kitti-yolo":
        from .kitti_yolo import convert_kitti_yolo

        w = convert_kitti_yolo(args.src, args.out, args.copy)
    elif args.cmd == "kitti":
        from .kitti import convert_kitti

        w = convert_kitti(args.src, args.out, args.val_fraction, args.seed, args.copy)
    elif args.cmd == "bdd100k":
        from .bdd100k import convert_bdd100k

        w = convert_bdd100k(args.src, args.out, args.copy, images=args.images, labels=args.labels)
    elif args.cmd == "acdc":
        from .acdc import convert_acdc

        w = convert_acdc(args.src, args.out, args.copy, with_ref=args.with_ref)
    else:
        from .coco import convert_coco

        w = convert_coco({"train": Path(args.train_json), "val": Path(args.val_json)}, Path(args.src), Path(args.out),
                         dataset=args.dataset, copy=args.copy)
    print(w.stats.summary())
    print(f"wrote {Path(args.out) / 'data.yaml'}")
    return w


if __name__ == "__main__":
    main(get_args_parser().parse_args(sys.argv[1:]))
