"""The built-in demo dataset: generated deterministically on first use, in seconds.

Scenes are textured backgrounds with three object classes drawn as simple shapes, plus *distractors* that resemble
a class (the things a VLM hallucinates on):

=====  ========  ===========================================  ===========================================
id     class     object                                        distractor (resembles the class)
=====  ========  ===========================================  ===========================================
0      car       filled box with two dark wheels               the same box without wheels
1      person    tall bar with a round head                    a tall bar with no head (a pole)
2      sign      filled disc with a white rim                  a hollow ring
=====  ========  ===========================================  ===========================================

Validation labels are clean. Train labels are corrupted by ``noise.corrupt_boxes`` (missed objects, loose
boxes, wrong classes, boxes on distractors); ``noise.json`` records which. A ``clean/`` twin of the train split
(hard links, no copies) holds the clean train labels for the upper-bound benchmark.

Layout under ``root``: ``images/{train,val}``, ``labels/{train,val}`` (noisy train), ``noise.json``,
``clean/images/train``, ``clean/labels/train``, ``demo.json`` (the generation settings, written last: a folder
without it is incomplete), ``.demo.lock`` (held while generating, so concurrent first uses build it once).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from filelock import FileLock

from .noise import NoiseRates, corrupt_boxes, format_yolo_line, write_text_atomic

NAMES = {0: "car", 1: "person", 2: "sign"}
VERSION = 1  # bump when the generator changes, so an old folder is rebuilt


def _background(rng: np.random.Generator, size: int) -> np.ndarray:
    base = rng.integers(40, 200, 3)
    grad = np.linspace(0, 1, size)[:, None, None] * rng.integers(-60, 60, 3)[None, None]
    img = np.clip(base[None, None] + grad + rng.normal(0, 12, (size, size, 3)), 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(2, 6))):  # clutter: blurred blobs that are neither objects nor distractors
        c = tuple(int(x) for x in rng.integers(0, 256, 3))
        p = tuple(int(x) for x in rng.integers(0, size, 2))
        cv2.ellipse(img, p, tuple(int(x) for x in rng.integers(3, 12, 2)), 0, 0, 360, c, -1)
    return cv2.GaussianBlur(img, (3, 3), 0)


def _draw(img, cls: int, x1: int, y1: int, x2: int, y2: int, color, distractor: bool) -> None:
    w, h = x2 - x1, y2 - y1
    if cls == 0:  # car: body (+ wheels)
        body_bottom = y2 - (0 if distractor else h // 4)
        cv2.rectangle(img, (x1, y1 + h // 6), (x2, body_bottom), color, -1)
        if not distractor:
            r = max(2, h // 4)
            for cx in (x1 + w // 4, x2 - w // 4):
                cv2.circle(img, (cx, y2 - r), r, (20, 20, 20), -1)
    elif cls == 1:  # person: body (+ head)
        r = max(2, w // 2)
        top = y1 if distractor else y1 + 2 * r
        cv2.rectangle(img, (x1, top), (x2, y2), color, -1)
        if not distractor:
            cv2.circle(img, ((x1 + x2) // 2, y1 + r), r, color, -1)
    else:  # sign: disc with a white rim (distractor: a hollow ring)
        c, r = ((x1 + x2) // 2, (y1 + y2) // 2), max(3, min(w, h) // 2)
        if distractor:
            cv2.circle(img, c, r, color, max(1, r // 4))
        else:
            cv2.circle(img, c, r, (245, 245, 245), -1)
            cv2.circle(img, c, max(1, int(r * 0.75)), color, -1)


def _shape_box(rng: np.random.Generator, cls: int, size: int) -> tuple[int, int, int, int]:
    s = size / 128
    if cls == 0:
        w, h = rng.integers(int(22 * s), int(44 * s)), rng.integers(int(12 * s), int(22 * s))
    elif cls == 1:
        w = rng.integers(int(6 * s), int(11 * s))
        h = int(w * rng.uniform(2.6, 3.6))
    else:
        w = h = rng.integers(int(12 * s), int(24 * s))
    x1, y1 = rng.integers(0, size - w), rng.integers(0, size - h)
    return int(x1), int(y1), int(x1 + w), int(y1 + h)


def _iou(a, b) -> float:
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter + 1e-9)


def make_scene(rng: np.random.Generator, size: int = 128, max_objects: int = 5, max_distractors: int = 2):
    """Draw one scene.

    Returns:
        img (np.ndarray): (size, size, 3) BGR uint8.
        boxes (list): True objects as normalised ``(cls, cx, cy, w, h)``.
        distractors (list): Distractors as normalised ``(resembled cls, cx, cy, w, h)``.
    """
    img = _background(rng, size)
    placed, boxes, distractors = [], [], []
    n_obj, n_dis = int(rng.integers(1, max_objects + 1)), int(rng.integers(0, max_distractors + 1))
    for j in range(n_obj + n_dis):
        cls = int(rng.integers(0, len(NAMES)))
        for _ in range(20):  # rejection sampling: little overlap between shapes
            b = _shape_box(rng, cls, size)
            if all(_iou(b, p) < 0.1 for p in placed):
                break
        else:
            continue
        placed.append(b)
        color = tuple(int(x) for x in rng.integers(0, 256, 3))
        distractor = j >= n_obj
        _draw(img, cls, *b, color, distractor)
        x1, y1, x2, y2 = b
        rec = (cls, (x1 + x2) / 2 / size, (y1 + y2) / 2 / size, (x2 - x1) / size, (y2 - y1) / size)
        (distractors if distractor else boxes).append(rec)
    return img, boxes, distractors


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def make_demo(
    root: str | Path,
    n_train: int = 400,
    n_val: int = 200,
    size: int = 128,
    seed: int = 0,
    rates: NoiseRates | None = None,
    force: bool = False,
) -> Path:
    """Generate the demo dataset under ``root`` (skipped when an identical one is already there).

    Args:
        root: Output folder.
        n_train, n_val: Number of images per split.
        size: Square image side in pixels.
        seed: Seed of the scenes and of the noise.
        rates (NoiseRates, optional): Train label noise; the default VLM-like profile if None.
        force: Rebuild even if present.

    Returns:
        (Path): ``root``.
    """
    root = Path(root)
    rates = (rates or NoiseRates()).validate(len(NAMES))
    spec = {"version": VERSION, "n_train": n_train, "n_val": n_val, "size": size, "seed": seed, "rates": asdict(rates)}
    marker = root / "demo.json"
    if not force and _is_built(marker, spec):
        return root
    root.mkdir(parents=True, exist_ok=True)
    # two runs started at once on a fresh machine (the benchmarks' --jobs 2) would otherwise delete and rewrite each
    # other's images; the second waits here and then finds the dataset built
    with FileLock(str(root / ".demo.lock")):
        if force or not _is_built(marker, spec):
            _generate(root, marker, spec, n_train, n_val, size, seed, rates)
    return root


def _is_built(marker: Path, spec: dict) -> bool:
    try:
        return json.loads(marker.read_text()).get("spec") == spec
    except (OSError, ValueError):  # missing, or a partial write from an interrupted older version
        return False


def _generate(root: Path, marker: Path, spec: dict, n_train: int, n_val: int, size: int, seed: int,
              rates: NoiseRates) -> None:
    marker.unlink(missing_ok=True)  # an interrupted rebuild must not look finished
    for sub in ("images", "labels", "clean"):
        shutil.rmtree(root / sub, ignore_errors=True)
    scene_rng = np.random.default_rng(seed)
    noise_rng = np.random.default_rng(seed + 1)
    log, counts = {}, {}
    for split, n in (("train", n_train), ("val", n_val)):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            stem = f"{split}_{i:05d}"
            img, boxes, distractors = make_scene(scene_rng, size)
            im_path = root / "images" / split / f"{stem}.jpg"
            cv2.imwrite(str(im_path), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            clean = "".join(format_yolo_line(*b) + "\n" for b in boxes)
            if split == "val":
                write_text_atomic(root / "labels" / split / f"{stem}.txt", clean)
                continue
            noisy, tags, missed = corrupt_boxes(boxes, rates, len(NAMES), noise_rng, distractors)
            write_text_atomic(root / "labels" / split / f"{stem}.txt", "".join(format_yolo_line(*b) + "\n" for b in noisy))
            write_text_atomic(root / "clean" / "labels" / split / f"{stem}.txt", clean)
            _link(im_path, root / "clean" / "images" / split / im_path.name)
            log[stem] = {"tags": tags, "missed": [list(boxes[k]) for k in missed]}
            counts["true"] = counts.get("true", 0) + len(boxes)
            counts["missed"] = counts.get("missed", 0) + len(missed)
            for t in tags:
                counts[t] = counts.get(t, 0) + 1
    write_text_atomic(root / "noise.json", json.dumps({"rates": asdict(rates), "seed": seed, "images": log}))
    write_text_atomic(marker, json.dumps({"spec": spec, "counts": counts}, indent=1))



def simulated_auto_labels(demo_root: str | Path, out: str | Path, seed: int = 0, missed_seen: float = 1.0,
                          false_boxes: float = 0.0) -> Path:
    """A demo dataset with *simulated* teacher auto labels (``auto_labels/train/*.npz``) for soft distillation.

    The demo has no real teacher (the offline OWLv2 is random), so the experiment runner's demo preset simulates the
    scores a VLM gives its boxes, as an assumption stated here: every noisy train box keeps its label class on top,
    with a score in U(0.5, 0.95) for a correct class (clean or loose box), U(0.3, 0.6) for a wrong class (the true
    class then gets U(0.15, 0.45)), U(0.3, 0.5) for a box on a distractor or on background; each missed object
    becomes an auto label of its class scored U(0.05, 0.3), below the 0.3 pseudo-label threshold (what a VLM saw but
    pseudo labelling threw away). Other classes get U(0, 0.1). Images are linked, labels copied (the pseudo labels
    are the demo's noisy ones). Returns the new dataset's yaml.

    Two knobs make the teacher less kind (their defaults keep the scores above): ``missed_seen``, the share of missed
    objects scored U(0.05, 0.3) (the others U(0, 0.05): the teacher did not see them); ``false_boxes``, the mean
    (Poisson) number of boxes per train image the teacher scores U(0.05, 0.3) for a random class at a random place,
    sized like a random one of the image's labels (U(0.05, 0.2) per side in an image without labels), which match
    nothing. The noise log and the clean twin are copied along, for the noise probe.
    """
    from .labeller import save_npz_atomic

    demo_root, out = Path(demo_root), Path(out)
    log = json.loads((demo_root / "noise.json").read_text())["images"]
    rng = np.random.default_rng(seed)
    nc = len(NAMES)
    for split in ("train", "val"):
        for im in sorted((demo_root / "images" / split).glob("*.jpg")):
            _link(im, out / "images" / split / im.name)
            lab = demo_root / "labels" / split / f"{im.stem}.txt"
            write_text_atomic(out / "labels" / split / lab.name, lab.read_text() if lab.exists() else "")
    for stem, rec in log.items():
        noisy = [tuple(float(x) for x in ln.split()) for ln in
                 (demo_root / "labels" / "train" / f"{stem}.txt").read_text().splitlines() if ln.strip()]
        clean = [tuple(float(x) for x in ln.split()) for ln in
                 (demo_root / "clean" / "labels" / "train" / f"{stem}.txt").read_text().splitlines() if ln.strip()]
        missed = [tuple(m) for m in rec["missed"]]
        kept_clean = [c for c in clean if not any(np.allclose(c, m) for m in missed)]  # noisy boxes follow these
        boxes, scores = [], []
        for i, (b, tag) in enumerate(zip(noisy, rec["tags"])):
            s = rng.uniform(0.0, 0.1, nc)
            c = int(b[0])
            if tag in ("halluc", "background"):
                s[c] = rng.uniform(0.3, 0.5)
            elif "wrong" in tag:
                s[c] = rng.uniform(0.3, 0.6)
                if i < len(kept_clean):
                    s[int(kept_clean[i][0])] = rng.uniform(0.15, 0.45)
            else:
                s[c] = rng.uniform(0.5, 0.95)
            boxes.append(b[1:])
            scores.append(s)
        for m in missed:
            s = rng.uniform(0.0, 0.05, nc)
            seen = missed_seen >= 1.0 or rng.random() < missed_seen
            s[int(m[0])] = rng.uniform(0.05, 0.3) if seen else rng.uniform(0.0, 0.05)
            boxes.append(m[1:])
            scores.append(s)
        for _ in range(int(rng.poisson(false_boxes)) if false_boxes > 0 else 0):
            s = rng.uniform(0.0, 0.05, nc)
            s[int(rng.integers(nc))] = rng.uniform(0.05, 0.3)
            w, h = noisy[int(rng.integers(len(noisy)))][3:5] if noisy else rng.uniform(0.05, 0.2, 2)
            cx, cy = float(rng.uniform(w / 2, 1 - w / 2)), float(rng.uniform(h / 2, 1 - h / 2))
            boxes.append((cx, cy, float(w), float(h)))
            scores.append(s)
        save_npz_atomic(out / "auto_labels" / "train" / f"{stem}.npz",
                        boxes=np.array(boxes, np.float32).reshape(-1, 4), scores=np.array(scores, np.float16).reshape(-1, nc),
                        objectness=np.array([max(s) for s in scores], np.float16), image_size=np.array([0, 0], np.int32))
    for extra in ("noise.json", "clean"):  # the noise probe's truth: read by the probe only, never by training
        src = demo_root / extra
        if src.is_file():
            write_text_atomic(out / extra, src.read_text())
        elif src.is_dir() and not (out / extra).exists():
            shutil.copytree(src, out / extra, symlinks=True)
    import yaml

    y = out / "data.yaml"
    write_text_atomic(y, yaml.safe_dump({"path": str(out.resolve()), "train": "images/train", "val": "images/val",
                                         "names": NAMES, "teacher": "simulated (yolov5_coteach.demo.simulated_auto_labels)"}))
    return y
