"""Pseudo-box mining (issue 12, beyond the paper): objects both models detect and no label covers become boxes.

A missed object is taught as background, and no selection can drop a box that is not there. Co-mining (Wang et al.,
AAAI 2021) uses two detectors' agreement to recover such objects. Here, once the forget rate is above 0, each model's
detections of the current mini-batch (the live models, on the augmented images: the same views they are trained on)
are taken above ``mine_conf`` after per-class NMS; a detection of f and one of g of the same class that overlap
(IoU ≥ ``iou_agree``) and overlap no label (IoU < ``iou_label`` with every labelled box of the image, any class) nor
sit in an ignore region make one mined box (the mean of the two boxes, class the agreed one), appended to the batch's targets for both models'
assignment. Mined boxes then take part in the selection like any label.

The mined pool (``mine_pool``, opt-in): the live mining above sees each object only in the crop of the current mosaic,
so it forgets it at the next view. At each epoch start ``trainer.refresh_mined_pool`` runs both EMA models over the
unaugmented train images, finds the same agreed unlabelled objects per image, and ``update_pool`` tracks how many
passes in a row found each; ``pooled_boxes`` (those found ``mine_pool`` passes in a row) join the image's labels for
the coming epoch, so every augmented view carries them, until a pass misses them.

Pure tensor functions; the loss families only supply their detections (``detections``: ``(B, N, 4 + nc)``,
normalised ``xyxy`` and per-class scores).
"""

from __future__ import annotations

import torch
import torchvision

from .compat import xywh2xyxy, xyxy2xywh
from .ignore_regions import IGNORE_CLASS, points_in_regions


def top_detections(boxes: torch.Tensor, scores: torch.Tensor, conf: float, iou: float = 0.6) -> torch.Tensor:
    """One image's detections above ``conf`` (best class per box) after per-class NMS: ``(n, 6)`` xyxy, conf, cls.

    Examples:
        >>> b = torch.tensor([[0.1, 0.1, 0.3, 0.3], [0.11, 0.1, 0.3, 0.3], [0.6, 0.6, 0.8, 0.8]])
        >>> s = torch.tensor([[0.9, 0.0], [0.8, 0.0], [0.1, 0.2]])
        >>> [round(v, 2) for v in top_detections(b, s, 0.5)[:, 4:].view(-1).tolist()]  # 2nd: duplicate; 3rd: 0.2
        [0.9, 0.0]
    """
    c, k = scores.max(1)
    m = c >= conf
    boxes, c, k = boxes[m].float(), c[m].float(), k[m]
    if not len(c):
        return boxes.new_zeros((0, 6))
    keep = torchvision.ops.batched_nms(boxes, c, k, iou)
    return torch.cat([boxes[keep], c[keep, None], k[keep, None].float()], 1)


def agreed_unlabelled(det_f: torch.Tensor, det_g: torch.Tensor, labels: torch.Tensor, iou_agree: float = 0.5,
                      iou_label: float = 0.3, regions: torch.Tensor | None = None) -> torch.Tensor:
    """Objects both models detect and no label covers, in one image: ``(m, 5)`` class, then the mean xyxy box.

    Each of f's detections is paired with g's best-overlapping detection of the same class; a pair counts when it
    overlaps by at least ``iou_agree`` and the mean box overlaps every label (``labels``: (L, 4) xyxy, any class) by
    less than ``iou_label``, and its centre is in none of the image's ignore ``regions`` ((R, 4) xyxy: what the
    annotation leaves undecided stays undecided). One g detection backs at most one mined box (f's detections in
    confidence order).

    Examples:
        >>> f = torch.tensor([[0.1, 0.1, 0.3, 0.3, 0.9, 1.0], [0.5, 0.5, 0.7, 0.7, 0.8, 0.0]])
        >>> g = torch.tensor([[0.1, 0.12, 0.3, 0.3, 0.7, 1.0], [0.5, 0.5, 0.7, 0.7, 0.9, 2.0]])
        >>> [round(v, 2) for v in agreed_unlabelled(f, g, torch.zeros(0, 4)).view(-1).tolist()]  # f's 2nd: g's class differs
        [1.0, 0.1, 0.11, 0.3, 0.3]
    """
    if not len(det_f) or not len(det_g):
        return det_f.new_zeros((0, 5))
    iou = torchvision.ops.box_iou(det_f[:, :4], det_g[:, :4])
    iou[det_f[:, 5:6] != det_g[:, 5].view(1, -1)] = 0.0
    out, used = [], torch.zeros(len(det_g), dtype=torch.bool, device=det_g.device)
    for i in torch.argsort(det_f[:, 4], descending=True).tolist():
        row = iou[i].masked_fill(used, 0.0)
        j = int(row.argmax())
        if float(row[j]) < iou_agree:
            continue
        box = (det_f[i, :4] + det_g[j, :4]) / 2
        if len(labels) and float(torchvision.ops.box_iou(box[None], labels.to(box)).max()) >= iou_label:
            continue
        if regions is not None and len(regions):
            centre = ((box[:2] + box[2:]) / 2)[None]
            if bool(points_in_regions(centre, regions, torch.zeros(len(regions), dtype=torch.long), 1).any()):
                continue
        used[j] = True
        out.append(torch.cat([det_f[i, 5:6], box]))
    return torch.stack(out) if out else det_f.new_zeros((0, 5))


def append_targets(batch: dict, mined: list[torch.Tensor]) -> dict:
    """A copy of ``batch`` with each image's mined boxes (``(m, 5)`` class + normalised xyxy) added to its targets.

    Rows stay grouped by image in image order (what Ultralytics' collate gives and the assigners rely on); an image's
    labels come first, then its mined boxes. Only ``batch_idx``, ``cls``, ``bboxes`` (normalised xywh) and, where the
    batch has them, ``box_id`` (−1 for a mined box, ``memory.py``) change; ``mined`` (bool per row) marks the added ones.

    Examples:
        >>> b = {"batch_idx": torch.tensor([0.0, 1.0]), "cls": torch.tensor([[2.0], [0.0]]),
        ...      "bboxes": torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.5, 0.5, 0.4, 0.4]])}
        >>> out = append_targets(b, [torch.tensor([[1.0, 0.0, 0.0, 0.2, 0.2]]), torch.zeros(0, 5)])
        >>> out["batch_idx"].tolist(), out["cls"].view(-1).tolist(), out["mined"].tolist()
        ([0.0, 0.0, 1.0], [2.0, 1.0, 0.0], [False, True, False])
    """
    rows = [(i, m) for i, m in enumerate(mined) if len(m)]
    if not rows:
        return batch
    bidx, cls, boxes = batch["batch_idx"].view(-1), batch["cls"], batch["bboxes"]
    dev = boxes.device
    new_idx = torch.cat([torch.full((len(m),), float(i), device=dev) for i, m in rows]).to(bidx.dtype)
    new_cls = torch.cat([m[:, :1] for _, m in rows]).to(dev, cls.dtype)
    new_box = xyxy2xywh(torch.cat([m[:, 1:] for _, m in rows]).to(dev, boxes.dtype))
    all_idx = torch.cat([bidx.to(dev), new_idx])
    order = torch.sort(all_idx, stable=True).indices  # labels first within an image (stable), images in order
    out = dict(batch)
    out["batch_idx"] = all_idx[order]
    out["cls"] = torch.cat([cls.view(-1, 1).to(dev), new_cls.view(-1, 1)])[order]
    out["bboxes"] = torch.cat([boxes, new_box])[order]
    if batch.get("box_id") is not None:  # selection memory: a mined box has no id
        ids = batch["box_id"].view(-1).to(dev)
        out["box_id"] = torch.cat([ids, torch.full((len(new_idx),), -1, dtype=ids.dtype, device=dev)])[order]
    was = batch.get("mined")
    was = torch.zeros(len(bidx), dtype=torch.bool, device=dev) if was is None else was.view(-1).bool().to(dev)
    out["mined"] = torch.cat([was, torch.ones(len(new_idx), dtype=torch.bool, device=dev)])[order]
    return out


def mine_batch(batch: dict, det_f: torch.Tensor, det_g: torch.Tensor, conf: float, iou_agree: float = 0.5,
               iou_label: float = 0.3) -> tuple[dict, int]:
    """The batch with the boxes both models agree on and no label covers added; and how many were added.

    Args:
        batch (dict): Ultralytics batch (``batch_idx``, ``cls``, ``bboxes`` normalised xywh).
        det_f, det_g (torch.Tensor): (B, N, 4 + nc) each model's detections, normalised xyxy and class scores.
        conf (float): Confidence each model needs (``mine_conf``).
    """
    dev = det_f.device
    bidx = batch["batch_idx"].view(-1).long().to(dev)
    labels = xywh2xyxy(batch["bboxes"].float().to(dev))
    regions = batch.get("ignore_bboxes")  # ignore regions (ignore_regions.split_ignore_rows), normalised xywh
    ridx = None
    if regions is not None and len(regions):
        ridx = batch["ignore_batch_idx"].view(-1).long().to(dev)
        regions = xywh2xyxy(regions.float().to(dev))
        kind = batch.get("ignore_kind")
        if kind is not None:  # the ignore band may hold the very objects mining finds: no bar to it
            bar = kind.view(-1).to(dev) == IGNORE_CLASS
            regions, ridx = regions[bar], ridx[bar]
    mined = []
    for b in range(det_f.shape[0]):
        df = top_detections(det_f[b, :, :4], det_f[b, :, 4:], conf)
        dg = top_detections(det_g[b, :, :4], det_g[b, :, 4:], conf)
        reg = regions[ridx == b] if regions is not None else None
        mined.append(agreed_unlabelled(df, dg, labels[bidx == b], iou_agree, iou_label, reg))
    return append_targets(batch, mined), int(sum(len(m) for m in mined))


def update_pool(pool: torch.Tensor, found: torch.Tensor, iou: float = 0.5) -> torch.Tensor:
    """One image's mined pool after one more epoch's pass: ``(p, 6)`` class, xyxy, streak (``mine_pool``).

    ``pool`` holds the candidates of the previous passes with the number of passes in a row that found them;
    ``found`` (``(m, 5)`` class + xyxy, ``agreed_unlabelled``) is this pass. A found box of the same class that
    overlaps a candidate by at least ``iou`` continues its streak (best overlap first, one candidate per box) and
    takes this pass's box; any other found box starts a streak of 1; a candidate this pass did not find is dropped:
    an object stays mined only while both models keep seeing it.

    Examples:
        >>> old = torch.tensor([[0.0, 0.1, 0.1, 0.3, 0.3, 2.0], [1.0, 0.5, 0.5, 0.7, 0.7, 1.0]])
        >>> new = torch.tensor([[0.0, 0.1, 0.12, 0.3, 0.3], [2.0, 0.6, 0.1, 0.8, 0.3]])
        >>> update_pool(old, new)[:, [0, 5]].tolist()  # the car goes on (streak 3), the person is gone, a sign starts
        [[0.0, 3.0], [2.0, 1.0]]
    """
    found = found.float().view(-1, 5)
    streak = torch.ones(len(found), device=found.device)
    if len(pool) and len(found):
        pool = pool.to(found)
        ov = torchvision.ops.box_iou(found[:, 1:], pool[:, 1:5])
        ov[found[:, :1] != pool[:, 0].view(1, -1)] = 0.0  # same class only
        taken = torch.zeros(len(pool), dtype=torch.bool, device=found.device)
        for i in torch.argsort(ov.max(1).values, descending=True).tolist():
            row = ov[i].masked_fill(taken, 0.0)
            j = int(row.argmax())
            if float(row[j]) >= iou:
                taken[j] = True
                streak[i] = pool[j, 5] + 1
    return torch.cat([found, streak[:, None]], 1)


def pooled_boxes(pool: torch.Tensor, epochs: int) -> torch.Tensor:
    """The candidates found in at least ``epochs`` passes in a row: ``(q, 5)`` class + xyxy (the boxes to train on).

    Examples:
        >>> pooled_boxes(torch.tensor([[0.0, 0.1, 0.1, 0.3, 0.3, 2.0], [2.0, 0.6, 0.1, 0.8, 0.3, 1.0]]), 2)[:, 0].tolist()
        [0.0]
    """
    return pool[pool[:, 5] >= epochs, :5] if len(pool) else pool.new_zeros((0, 5))
