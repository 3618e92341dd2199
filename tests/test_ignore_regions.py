"""Ignore regions in training (issue 16): pure functions by hand, both loss families on tiny models, the dataset
through Ultralytics' augmentation, and one short training run."""

import numpy as np
import pytest
import torch
import yaml

from yolov5_coteach.ignore_regions import (
    BAND_CLASS,
    IGNORE_CLASS,
    IgnoreRegionDataset,
    points_in_regions,
    regions_to_pixels,
    split_ignore_rows,
)


def test_split_ignore_rows_keeps_order_and_always_sets_the_keys():
    b = {"cls": torch.tensor([[0.0], [-1.0], [2.0], [-1.0]]), "bboxes": torch.arange(16.0).view(4, 4),
         "batch_idx": torch.tensor([0.0, 0.0, 1.0, 2.0])}
    b = split_ignore_rows(b)
    assert b["cls"].view(-1).tolist() == [0.0, 2.0] and b["batch_idx"].tolist() == [0.0, 1.0]
    assert b["bboxes"][:, 0].tolist() == [0.0, 8.0]
    assert b["ignore_bboxes"][:, 0].tolist() == [4.0, 12.0] and b["ignore_batch_idx"].tolist() == [0.0, 2.0]
    empty = split_ignore_rows({"cls": torch.zeros(2, 1), "bboxes": torch.zeros(2, 4), "batch_idx": torch.zeros(2)})
    assert empty["ignore_bboxes"].shape == (0, 4) and empty["cls"].shape == (2, 1)


def test_points_in_regions_by_hand():
    # a 64 x 32 input; image 1 has the region x 0..32, y 0..16 (normalised cx .25 cy .25 w .5 h .5)
    batch = {"ignore_bboxes": torch.tensor([[0.25, 0.25, 0.5, 0.5]]), "ignore_batch_idx": torch.tensor([1.0])}
    boxes, images = regions_to_pixels(batch, (32, 64))  # (h, w)
    assert boxes.tolist() == [[0.0, 0.0, 32.0, 16.0]] and images.tolist() == [1]
    pts = torch.tensor([[4.0, 4.0], [31.0, 15.0], [40.0, 4.0], [4.0, 20.0]])
    m = points_in_regions(pts, boxes, images, 3)
    assert m.tolist() == [[False] * 4, [True, True, False, False], [False] * 4]
    assert not points_in_regions(pts, torch.zeros(0, 4), torch.zeros(0), 2).any()


def _anchor_free_case():
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.loss import AnchorFreeLoss

    model = make_model(0)
    batch = make_batch()
    # image 1's upper-right corner (x 0.75-1, y 0-0.25) is an ignore region; its boxes are centred and lower-left
    batch["ignore_bboxes"] = torch.tensor([[0.875, 0.125, 0.25, 0.25]])
    batch["ignore_batch_idx"] = torch.tensor([1.0])
    return model, batch, AnchorFreeLoss(model)


def test_anchor_free_background_in_a_region_is_not_taught():
    model, batch, fam = _anchor_free_case()
    d = fam.decode(model(batch["img"]))
    d.pred_scores.retain_grad()
    a = fam.assign(d, batch)
    assert a.region is not None and a.region[1].any() and not a.region[0].any()
    assert not (a.region & a.fg).any()  # positives are never in the region mask
    loss, _ = fam.masked_loss(d, a)
    loss.sum().backward()
    g = d.pred_scores.grad
    assert torch.count_nonzero(g[1][a.region[1]]) == 0  # no background gradient inside the region
    outside = ~a.region[1] & ~a.fg[1]
    assert torch.count_nonzero(g[1][outside]) > 0  # the rest of image 1 is background as usual
    # without the region the same anchors are taught as background
    plain = {k: v for k, v in batch.items() if not k.startswith("ignore_")}
    d2 = fam.decode(model(plain["img"]))
    d2.pred_scores.retain_grad()
    fam.masked_loss(d2, fam.assign(d2, plain))[0].sum().backward()
    assert torch.count_nonzero(d2.pred_scores.grad[1][a.region[1]]) > 0


def test_anchor_head_cells_in_a_region_leave_the_objectness_bce():
    from tests.test_anchor import _batch, _model
    from yolov5_coteach.anchor.loss import AnchorLoss

    model = _model(3)
    batch = _batch(3)
    # image 1 has no targets: its left half is an ignore region
    batch["ignore_bboxes"] = torch.tensor([[0.25, 0.5, 0.5, 1.0]])
    batch["ignore_batch_idx"] = torch.tensor([1.0])
    p = [t.detach().requires_grad_(True) for t in model(batch["img"])]
    fam = AnchorLoss(model)
    a = fam.assign(p, batch)
    assert a.regions is not None
    fam.masked_loss(p, a)[0].sum().backward()
    ny, nx = p[0].shape[2:4]
    assert torch.count_nonzero(p[0].grad[1, :, :, : nx // 2, 4]) == 0  # left half: ignored
    assert torch.count_nonzero(p[0].grad[1, :, :, nx // 2:, 4]) > 0  # right half: background
    assert torch.count_nonzero(p[0].grad[0, ..., 4]) > 0  # other images untouched
    # image 0's positives in a region keep their objectness target: a region over image 0 changes no positive term
    batch0 = dict(batch, ignore_bboxes=torch.tensor([[0.5, 0.5, 1.0, 1.0]]), ignore_batch_idx=torch.tensor([0.0]))
    q = [t.detach().requires_grad_(True) for t in p]
    a0 = fam.assign(q, batch0)
    fam.masked_loss(q, a0)[0].sum().backward()
    b, an, gj, gi = a0.pos.indices[0]
    m = b == 0
    assert torch.count_nonzero(q[0].grad[b[m], an[m], gj[m], gi[m], 4]) > 0


def _dataset_with_regions(tmp_path, tiny_demo, folder="ignore"):
    import shutil

    root = tmp_path / "d"
    shutil.copytree(tiny_demo.parent / "demo", root, ignore=shutil.ignore_patterns("*.cache"))
    ims = sorted((root / "images" / "train").glob("*.jpg"))
    (root / folder / "train").mkdir(parents=True)
    for im in ims[:8]:
        (root / folder / "train" / f"{im.stem}.txt").write_text("0.1 0.1 0.15 0.15\n0.9 0.9 0.1 0.1\n")
    (root / folder / "train" / f"{ims[8].stem}.txt").write_text("0.5 0.5 oops 0.1\n")  # a bad sidecar: skipped
    data = tmp_path / "d.yaml"
    data.write_text(yaml.safe_dump({"path": str(root), "train": "images/train", "val": "images/val",
                                    "names": {0: "car", 1: "person", 2: "sign"}}))
    return root, data


def test_dataset_carries_regions_through_mosaic_and_skips_a_bad_sidecar(tmp_path, tiny_demo):
    from yolov5_coteach.compat import build_yolo_dataset, get_cfg

    root, data = _dataset_with_regions(tmp_path, tiny_demo)
    cfg = get_cfg(overrides={"imgsz": 64, "mosaic": 1.0, "fliplr": 0.5, "degrees": 5.0})
    ds = build_yolo_dataset(cfg, str(root / "images" / "train"), 8,
                            {"names": {0: "car", 1: "person", 2: "sign"}, "nc": 3, "channels": 3}, mode="train")
    ds = IgnoreRegionDataset.from_dataset(ds)
    assert isinstance(ds, IgnoreRegionDataset) and len(ds.regions) == 8 and ds.bad_sidecars == 1
    n_regions = 0
    for i in range(len(ds)):
        s = ds[i]
        cls = s["cls"].view(-1)
        assert ((cls == -1) | ((cls >= 0) & (cls < 3))).all()
        assert s["bboxes"].shape[0] == cls.shape[0]
        n_regions += int((cls == -1).sum())
    assert n_regions > 0  # regions survive mosaic / affine / flip as boxes do
    batch = split_ignore_rows(ds.collate_fn([ds[i] for i in range(4)]))
    assert (batch["cls"] >= 0).all() and batch["ignore_bboxes"].shape[1] == 4


@pytest.mark.slow
@pytest.mark.parametrize("folder", ["ignore", "ignore_band"])
def test_training_with_ignore_regions(tmp_path, tiny_demo, folder):
    """A pair trains with ignore regions (``ignore/``) or the ignore band (``ignore_band/``, ``ignore_band.py``): the
    loss never sees a region row, and each batch carries its regions' kind."""
    from yolov5_coteach import CoTeachTrainer

    _, data = _dataset_with_regions(tmp_path, tiny_demo, folder)
    t = CoTeachTrainer(overrides={"model": "yolov5n.yaml", "data": str(data), "epochs": 1, "imgsz": 64, "batch": 8,
                                  "device": "cpu", "workers": 0, "plots": False, "project": str(tmp_path),
                                  "name": "r", "ramp_epochs": 0, "drop_terms": "split", "val": False})
    seen, regions = [], []
    preprocess = t.preprocess_batch

    def spy(batch):  # what the loss receives: regions split off, no class -1 target left
        out = preprocess(batch)
        regions.append(len(out["ignore_bboxes"]))
        assert (out["cls"] >= 0).all()
        assert (out["ignore_kind"] == (BAND_CLASS if folder == "ignore_band" else IGNORE_CLASS)).all()
        return out

    t.preprocess_batch = spy
    t.add_callback("on_train_batch_end", lambda tr: seen.append(float(tr.loss.detach())))
    t.train()
    ds = t.train_loader.dataset
    assert isinstance(ds, IgnoreRegionDataset) and (ds.band if folder == "ignore_band" else ds.regions)
    assert sum(regions) > 0 and seen and all(np.isfinite(x) for x in seen)
    assert (t.save_dir / "weights" / "last.pt").is_file()
