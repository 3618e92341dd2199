"""AutoAnchor: check how well the anchors fit the training labels and re-fit them when they do not.

Ported from ultralytics/yolov5 (AGPL-3.0) at commit 5081342f04fb287fc2e5f2b5a4e06752b7937b1c, ``utils/autoanchor.py``
(``check_anchors``, ``kmean_anchors``). Differences from upstream:

- labels come from Ultralytics' dataset (``labels[i]["shape"]`` is (h, w), ``bboxes`` normalised xywh), turned into
  upstream's (w, h) in training pixels by ``label_wh``;
- every random draw comes from one seeded ``numpy.random.Generator`` (upstream uses the global RNGs), so every DDP
  rank and every rerun computes the same anchors;
- scipy is not a dependency here, so upstream's ``scipy.cluster.vq.kmeans(wh / sigma, n, iter=30)`` is a seeded
  Lloyd k-means on the same whitened points (``_kmeans``); the genetic evolution after it is upstream's.
"""

from __future__ import annotations

import numpy as np
import torch

from ..compat import LOGGER

PREFIX = "AutoAnchor: "


def label_wh(labels: list[dict], imgsz: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """(n, 2) label widths and heights in pixels at training size (long side ``imgsz``), upstream's ``wh``.

    Args:
        labels (list[dict]): Ultralytics dataset labels: ``shape`` (h, w) of the image, ``bboxes`` (k, 4) normalised xywh.
        imgsz (int): Training image size.
        rng (np.random.Generator, optional): If given, each image is scaled by U(0.9, 1.1) (upstream's augmentation).

    Examples:
        >>> label_wh([{"shape": (100, 200), "bboxes": np.array([[0.5, 0.5, 0.1, 0.2]])}], 640)  # a 200 wide image
        array([[64., 64.]], dtype=float32)
    """
    out = []
    for lb in labels:
        h, w = lb["shape"]
        s = imgsz / max(h, w)
        if rng is not None:
            s *= rng.uniform(0.9, 1.1)
        b = np.asarray(lb["bboxes"], dtype=np.float64).reshape(-1, 4)
        out.append(b[:, 2:4] * np.array([w * s, h * s]))
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 2), np.float32)


def anchor_metric(wh: torch.Tensor, k: torch.Tensor, thr: float = 4.0) -> tuple[float, float]:
    """Best possible recall (share of labels with an anchor within ratio ``thr``) and anchors above threshold per label.

    Examples:
        >>> anchor_metric(torch.tensor([[10.0, 10.0], [100.0, 10.0]]), torch.tensor([[10.0, 10.0]]))
        (0.5, 0.5)
    """
    r = wh[:, None] / k[None]
    x = torch.min(r, 1 / r).min(2)[0]  # worse side ratio of each label to each anchor
    best = x.max(1)[0]
    return float((best > 1 / thr).float().mean()), float((x > 1 / thr).float().sum(1).mean())


def _kmeans(x: np.ndarray, n: int, rng: np.random.Generator, iters: int = 30) -> np.ndarray:
    centres = x[rng.choice(len(x), n, replace=False)]
    for _ in range(iters):
        assign = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        new = np.stack([x[assign == j].mean(0) if (assign == j).any() else centres[j] for j in range(n)])
        if np.allclose(new, centres):
            break
        centres = new
    return centres


def kmean_anchors(wh0: np.ndarray, n: int = 9, img_size: int = 640, thr: float = 4.0, gen: int = 1000,
                  rng: np.random.Generator | None = None) -> np.ndarray:
    """Anchors from k-means on the label sizes, evolved by upstream's genetic algorithm; (n, 2) sorted by area."""
    rng = rng or np.random.default_rng(0)
    thr = 1 / thr

    def fitness(k, wh):
        r = wh[:, None] / torch.tensor(k, dtype=torch.float32)[None]
        best = torch.min(r, 1 / r).min(2)[0].max(1)[0]
        return float((best * (best > thr).float()).mean())

    small = int((wh0 < 3.0).any(1).sum())
    if small:
        LOGGER.warning(f"{PREFIX}Extremely small objects found: {small} of {len(wh0)} labels are <3 pixels in size")
    wh = wh0[(wh0 >= 2.0).any(1)].astype(np.float32)
    if n <= len(wh):
        s = wh.std(0) + 1e-9
        k = _kmeans(wh / s, n, rng) * s
    else:
        LOGGER.warning(f"{PREFIX}switching strategies from kmeans to random init ({len(wh)} labels < {n} anchors)")
        k = np.sort(rng.random(n * 2)).reshape(n, 2) * img_size
    wh_t = torch.tensor(wh)
    f, sh, mp, sigma = fitness(k, wh_t), k.shape, 0.9, 0.1
    for _ in range(gen):
        v = np.ones(sh)
        while (v == 1).all():  # mutate until a change occurs
            v = ((rng.random(sh) < mp) * rng.random() * rng.standard_normal(sh) * sigma + 1).clip(0.3, 3.0)
        kg = (k.copy() * v).clip(min=2.0)
        fg = fitness(kg, wh_t)
        if fg > f:
            f, k = fg, kg.copy()
    return k[np.argsort(k.prod(1))].astype(np.float32)


@torch.no_grad()
def check_anchors(head, labels: list[dict], imgsz: int, thr: float = 4.0, refit: bool = True, seed: int = 0) -> dict:
    """Upstream ``check_anchors``: re-fit the head's anchors in place when the best possible recall is below 0.98.

    Args:
        head (AnchorDetect): The head (anchors in grid units, ``stride`` set).
        labels (list[dict]): The training set's Ultralytics labels.
        imgsz (int): Training image size.
        thr (float): ``anchor_t``.
        refit (bool): False only reports (and warns below 0.98), as with autoanchor off.
        seed (int): Seed of the scale augmentation, k-means and evolution.

    Returns:
        (dict): ``bpr`` before, ``bpr_new`` after (== before if unchanged), ``changed``, ``anchors`` (pixels, (nl, na, 2)).
    """
    rng = np.random.default_rng(seed)
    wh = torch.tensor(label_wh(labels, imgsz, rng))
    stride = head.stride.to(head.anchor_wh.device).view(-1, 1, 1)
    anchors = head.anchor_wh.clone() * stride  # pixels
    bpr, aat = anchor_metric(wh, anchors.cpu().view(-1, 2), thr) if len(wh) else (1.0, 0.0)
    out = {"bpr": bpr, "bpr_new": bpr, "changed": False}
    msg = f"{PREFIX}{aat:.2f} anchors/target, {bpr:.3f} Best Possible Recall (BPR). "
    if bpr > 0.98:
        LOGGER.info(f"{msg}Current anchors are a good fit to dataset")
    elif not refit:
        LOGGER.warning(f"{msg}Anchors are a poor fit to the labels (autoanchor is off): BPR {bpr:.3f} < 0.98")
    else:
        LOGGER.info(f"{msg}Anchors are a poor fit to dataset, attempting to improve...")
        new = kmean_anchors(label_wh(labels, imgsz), n=head.anchor_wh.numel() // 2, img_size=imgsz, thr=thr, rng=rng)
        new_bpr = anchor_metric(wh, torch.tensor(new), thr)[0]
        if new_bpr > bpr:
            head.anchor_wh[:] = torch.tensor(new, device=head.anchor_wh.device).view_as(head.anchor_wh)
            head.check_anchor_order()  # in pixel space, as upstream
            head.anchor_wh /= stride
            head.grid = [torch.empty(0) for _ in range(head.nl)]  # cached inference grids are stale
            out.update(bpr_new=new_bpr, changed=True)
            LOGGER.info(f"{PREFIX}Done: new anchors, BPR {new_bpr:.3f}")
        else:
            LOGGER.info(f"{PREFIX}Done (original anchors better than new anchors, proceeding with original anchors)")
    out["anchors"] = (head.anchor_wh * stride).cpu()
    return out
