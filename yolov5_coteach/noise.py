"""Label-noise injector imitating VLM pseudo labels, on any YOLO dataset (module + CLI).

Noise types (each with its own rate, applied independently per box):

- ``miss``: a true object gets no box (a VLM miss); with ``small_side`` set, an object whose longer side is under
  that share of the image is missed with ``miss_small`` instead (a VLM missing far, small objects);
- ``loose``: each box edge moves by up to ``loose_scale`` × the box size (a loose or shifted box);
- ``wrong``: the class is replaced by another class (a confused prompt): a random other class, or, with
  ``wrong_to``, always that class (one prompt absorbing others, as "car" firing on vans and signs), and with
  ``wrong_from`` only boxes of that class are confused (systematic, one-way confusion rather than random);
- ``halluc``: a box on an object-like *distractor* (something resembling a class), labelled with the class it
  resembles. Only a generator that knows its distractors (``demo.py``) can place these; on a foreign dataset
  ``--halluc`` instead copies a real box of another image to a random place (weaker: such boxes usually land on
  background, and measured on the demo background hallucinations barely hurt training).
- ``background``: random boxes on background, a Poisson number per image with this mean, random class and size
  (a VLM firing on texture); tagged ``background``.

Every output box is tagged (``clean``, ``loose``, ``wrong``, ``halluc``) and every removed object recorded, in a
``noise.json`` sidecar, so the selection can be scored against the truth.

CLI:
    python -m yolov5_coteach.noise --src DATASET/labels/train --out NOISY/labels/train --miss 0.15 --seed 0
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass
class NoiseRates:
    """Per-box probabilities of each noise type (defaults: the demo's VLM-like profile)."""

    miss: float = 0.15  # drop a true box
    loose: float = 0.25  # jitter a box's edges
    loose_scale: float = 0.3  # max edge shift as a share of the box's width/height
    wrong: float = 0.1  # replace the class
    halluc: float = 0.7  # label a distractor (demo) / add a copied box (foreign datasets), per distractor or image
    background: float = 0.0  # mean number of random background boxes per image (Poisson)
    small_side: float = 0.0  # objects whose longer side is under this share of the image are "small" (0: none is)
    miss_small: float = 0.0  # the miss rate of small objects (used instead of ``miss`` for them)
    wrong_from: int = -1  # only boxes of this class get a wrong class (-1: any class)
    wrong_to: int = -1  # a wrong class is always this one (-1: a random other class)

    def validate(self, nc: int | None = None) -> NoiseRates:
        """Raise ``ValueError`` naming the key for a rate outside [0, 1] (``background``: [0, 20] boxes per image),
        or a ``wrong_from`` / ``wrong_to`` that is not -1 or a class id (under ``nc`` when given)."""
        for k, v in asdict(self).items():
            if k in ("wrong_from", "wrong_to"):
                if int(v) != v or v < -1 or (nc is not None and v >= nc):
                    top = f"{nc - 1}" if nc is not None else "nc - 1"
                    raise ValueError(f"noise option '{k}' must be -1 (any) or a class id in [0, {top}], got {v}")
            elif k == "background":  # a mean count per image, not a probability
                if not 0.0 <= float(v) <= 20.0:
                    raise ValueError(f"noise rate 'background' (boxes per image) must be in [0, 20], got {v}")
            elif not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"noise rate '{k}' must be in [0, 1], got {v}")
        if self.wrong_to >= 0 and self.wrong_to == self.wrong_from:
            raise ValueError(f"noise options 'wrong_from' and 'wrong_to' are the same class ({self.wrong_to})")
        return self


def parse_yolo_line(line: str, nc: int | None = None, where: str = "") -> tuple[int, float, float, float, float]:
    """Parse ``class cx cy w h`` (normalised); raise ``ValueError`` naming ``where`` on a bad line."""
    parts = line.split()
    if len(parts) != 5:
        raise ValueError(f"{where}: expected 5 fields 'class cx cy w h', got {len(parts)}")
    try:
        c = int(float(parts[0]))
        cx, cy, w, h = (float(x) for x in parts[1:])
    except ValueError as e:
        raise ValueError(f"{where}: non-numeric field in {line.strip()!r}") from e
    if c < 0 or (nc is not None and c >= nc):
        raise ValueError(f"{where}: class id {c} out of range [0, {nc})")
    if not all(0.0 <= v <= 1.0 for v in (cx, cy, w, h)):
        raise ValueError(f"{where}: coordinates must be normalised to [0, 1], got {line.strip()!r}")
    return c, cx, cy, w, h


def format_yolo_line(c: int, cx: float, cy: float, w: float, h: float) -> str:
    """Format one YOLO label line with 6 decimals."""
    return f"{int(c)} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}"


def _clip_xywh(x1, y1, x2, y2):
    x1, y1, x2, y2 = (min(max(v, 0.0), 1.0) for v in (x1, y1, x2, y2))
    return (x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1


def corrupt_boxes(
    boxes: list[tuple[int, float, float, float, float]],
    rates: NoiseRates,
    nc: int,
    rng: np.random.Generator,
    distractors: list[tuple[int, float, float, float, float]] = (),
) -> tuple[list[tuple], list[str], list[int]]:
    """Corrupt one image's true boxes (normalised ``(cls, cx, cy, w, h)``).

    Args:
        boxes: True boxes.
        rates (NoiseRates): Noise rates.
        nc (int): Number of classes (for ``wrong``).
        rng (np.random.Generator): Source of randomness (seeded by the caller for determinism).
        distractors: Object-like non-objects, each with the class it resembles; each is boxed with
            probability ``rates.halluc``.

    Returns:
        noisy: The noisy boxes.
        tags: One tag per noisy box: ``clean``, ``loose``, ``wrong``, ``loose+wrong``, ``halluc`` or ``background``.
        missed: Indices into ``boxes`` of the removed objects.
    """
    noisy, tags, missed = [], [], []
    for i, (c, cx, cy, w, h) in enumerate(boxes):
        small = rates.small_side > 0 and max(w, h) < rates.small_side
        if rng.random() < (rates.miss_small if small else rates.miss):
            missed.append(i)
            continue
        tag = []
        if rng.random() < rates.loose:
            s = rates.loose_scale
            dx1, dy1, dx2, dy2 = rng.uniform(-s, s, 4)
            x1, y1, x2, y2 = cx - w / 2 + dx1 * w, cy - h / 2 + dy1 * h, cx + w / 2 + dx2 * w, cy + h / 2 + dy2 * h
            if x2 - x1 > 0.2 * w and y2 - y1 > 0.2 * h:
                cx, cy, w, h = _clip_xywh(x1, y1, x2, y2)
                tag.append("loose")
        # the draw comes first and always, so a one-way confusion keeps the other boxes' random stream
        if nc > 1 and rng.random() < rates.wrong and rates.wrong_from in (-1, c) and rates.wrong_to != c:
            c = rates.wrong_to if rates.wrong_to >= 0 else int((c + rng.integers(1, nc)) % nc)
            tag.append("wrong")
        noisy.append((c, cx, cy, w, h))
        tags.append("+".join(tag) or "clean")
    for c, cx, cy, w, h in distractors:
        if rng.random() < rates.halluc:
            noisy.append((int(c), cx, cy, w, h))
            tags.append("halluc")
    if rates.background > 0:  # drawn only when asked, so the other profiles' random streams are unchanged
        for _ in range(int(rng.poisson(rates.background))):
            w, h = rng.uniform(0.08, 0.35, 2)
            noisy.append((int(rng.integers(0, max(nc, 1))), rng.uniform(w / 2, 1 - w / 2), rng.uniform(h / 2, 1 - h / 2),
                          float(w), float(h)))
            tags.append("background")
    return noisy, tags, missed


def read_label_file(path: Path, nc: int | None = None) -> tuple[list[tuple], list[str]]:
    """Read a YOLO label file; bad lines are skipped with a message naming ``file:line`` (returned as warnings)."""
    boxes, warnings = [], []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            boxes.append(parse_yolo_line(line, nc, where=f"{path}:{n}"))
        except ValueError as e:
            warnings.append(str(e))
    return boxes, warnings


def write_text_atomic(path: Path, text: str) -> None:
    """Write text through a temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def corrupt_dataset(src: Path, out: Path, rates: NoiseRates, nc: int, seed: int = 0) -> dict:
    """Corrupt every ``*.txt`` label file in ``src`` into ``out`` and write ``out/noise.json``.

    Without distractors, ``halluc`` adds (per image, with that probability) a copy of a random real box of another
    image, placed at a random position.

    Returns:
        (dict): Counts per noise type and the list of skipped bad lines.
    """
    rates.validate(nc)
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise FileNotFoundError(f"label folder not found: {src}")
    files = sorted(src.glob("*.txt"))
    rng = np.random.default_rng(seed)
    all_boxes, warnings = {}, []
    for f in files:
        all_boxes[f.name], w = read_label_file(f, nc)
        warnings += w
    pool = [b for bs in all_boxes.values() for b in bs]
    log, counts = {}, {"boxes_in": len(pool), "missed": 0}
    for name, boxes in all_boxes.items():
        distractors = []
        if pool and rng.random() < rates.halluc:
            c, _, _, w, h = pool[int(rng.integers(len(pool)))]
            distractors = [(c, rng.uniform(w / 2, 1 - w / 2), rng.uniform(h / 2, 1 - h / 2), w, h)]
        # the copied box was already drawn with probability rates.halluc: keep it for sure
        noisy, tags, missed = corrupt_boxes(boxes, NoiseRates(**{**asdict(rates), "halluc": 1.0}), nc, rng, distractors)
        write_text_atomic(out / name, "".join(format_yolo_line(*b) + "\n" for b in noisy))
        log[Path(name).stem] = {"tags": tags, "missed": [list(boxes[i]) for i in missed]}
        counts["missed"] += len(missed)
        for t in tags:
            counts[t] = counts.get(t, 0) + 1
    write_text_atomic(out / "noise.json", json.dumps({"rates": asdict(rates), "seed": seed, "images": log}))
    return {"counts": counts, "skipped_lines": warnings}


def get_args_parser() -> argparse.ArgumentParser:
    """CLI arguments."""
    p = argparse.ArgumentParser(description="Inject VLM-like label noise into a YOLO label folder.")
    p.add_argument("--src", required=True, help="folder of YOLO .txt label files")
    p.add_argument("--out", required=True, help="output folder for the noisy labels and noise.json")
    p.add_argument("--nc", type=int, required=True, help="number of classes")
    for k, v in asdict(NoiseRates()).items():
        p.add_argument(f"--{k.replace('_', '-')}", type=type(v), default=v)
    p.add_argument("--seed", type=int, default=0)
    return p


def main(args: argparse.Namespace) -> dict:
    """Run the injector and print a summary."""
    rates = NoiseRates(**{k: getattr(args, k) for k in asdict(NoiseRates())})
    try:
        res = corrupt_dataset(Path(args.src), Path(args.out), rates, args.nc, args.seed)
    except (ValueError, FileNotFoundError) as e:  # a bad rate or class id, a missing folder: one line, no traceback
        raise SystemExit(f"noise: error: {e}") from None
    for w in res["skipped_lines"]:
        print(f"WARNING skipped {w}")
    print(json.dumps(res["counts"]))
    return res


if __name__ == "__main__":
    from .console import run

    run(main, get_args_parser().parse_args())
