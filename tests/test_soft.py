"""Soft distillation (``--mode soft``): scores travel with their boxes through augmentation, one-hot scores give the
plain loss exactly, and one short run trains on auto labels."""

import random
import shutil

import numpy as np
import pytest
import torch
import yaml

from yolov5_coteach.soft import (
    SoftLabelDataset,
    auto_label_path_of,
    read_auto_labels,
    soft_rows,
    split_soft_scores,
)

NAMES = {0: "car", 1: "person", 2: "sign"}


def test_paths_rows_and_split_by_hand(tmp_path):
    assert str(auto_label_path_of("/d/images/train/a/b.jpg")) == "/d/auto_labels/train/a/b.npz"
    rows = soft_rows(np.array([[0.1, 0.7, 0.2], [0.9, 0.0, 0.3]], np.float32))
    assert np.allclose(rows, [[1.0, 0.1, 0.7, 0.2], [0.0, 0.9, 0.0, 0.3]])
    b = split_soft_scores({"cls": torch.tensor(rows)}, 3)
    assert b["cls"].view(-1).tolist() == [1.0, 0.0] and b["soft_scores"].shape == (2, 3)
    hard = split_soft_scores({"cls": torch.tensor([[2.0], [0.0]])}, 3)  # no scores: one-hot
    assert hard["soft_scores"].tolist() == [[0, 0, 1], [1, 0, 0]]
    p = tmp_path / "a.npz"
    np.savez(p, boxes=np.array([[0.5, 0.5, 0.2, 0.2], [0.95, 0.5, 0.2, 0.2], [0.3, 0.3, 0.1, 0.1]], np.float32),
             scores=np.array([[0.8, 0.1, 0.0], [0.0, 0.5, 0.0], [0.05, 0.02, 0.0]], np.float16))
    boxes, scores = read_auto_labels(p, 3, min_score=0.1)
    assert len(boxes) == 2  # the third box's best score 0.05 < 0.1
    assert boxes[1].tolist() == pytest.approx([0.925, 0.5, 0.15, 0.2], abs=1e-6)  # clipped to the image (x 0.85..1)
    with pytest.raises(ValueError, match="a.npz"):
        read_auto_labels(p, 4)


def test_one_hot_scores_give_the_plain_loss_and_soft_scores_change_the_class_target():
    from tests.test_loss import make_batch, make_model
    from yolov5_coteach.loss import AnchorFreeLoss

    model = make_model(0)
    fam = AnchorFreeLoss(model)
    batch = make_batch()
    preds = model(batch["img"])
    plain, _ = fam.masked_loss(fam.decode(preds), fam.assign(fam.decode(preds), batch))
    onehot = dict(batch, soft_scores=torch.nn.functional.one_hot(batch["cls"].view(-1).long(), 3).float())
    d = fam.decode(preds)
    a = fam.assign(d, onehot)
    assert torch.allclose(fam.masked_loss(d, a)[0], plain)
    soft = dict(batch, soft_scores=torch.tensor([[0.6, 0.3, 0.0], [0.0, 0.0, 0.9], [0.1, 0.5, 0.0], [0.0, 1.0, 0.0]]))
    a_s = fam.assign(d, soft)
    ts = a_s.target_scores[a_s.fg]
    align = a.target_scores[a.fg].sum(-1, keepdim=True)
    assert torch.allclose(ts, align * soft["soft_scores"][a.rows[a.fg]])  # alignment x the teacher's scores
    assert not torch.allclose(fam.masked_loss(d, a_s)[0], plain)


def test_anchor_head_one_hot_scores_equal_the_plain_loss():
    from tests.test_anchor import _batch, _model
    from yolov5_coteach.anchor.loss import AnchorLoss

    model = _model(3)
    batch = _batch(3)
    p = model(batch["img"])
    fam = AnchorLoss(model)
    plain = fam.masked_loss(p, fam.assign(p, batch))[0]
    onehot = dict(batch, soft_scores=torch.nn.functional.one_hot(batch["cls"].view(-1).long(), 3).float())
    assert torch.allclose(fam.masked_loss(p, fam.assign(p, onehot))[0], plain)
    half = dict(batch, soft_scores=onehot["soft_scores"] * 0.5)
    out = fam.masked_loss(p, fam.assign(p, half))[0]
    assert out[1] != plain[1] and out[2] != plain[2] and out[0] == plain[0]  # obj and cls change, box does not


ASPECTS = {0: 1.0, 1: 4.0, 2: 0.25}  # w/h of the box of class c


def make_auto_labelled(root, n=12, size=96):
    """Images with three boxes each and auto labels holding the same boxes, each with its own score vector."""
    import cv2

    rng = np.random.default_rng(0)
    for split in ("train", "val"):
        (root / "images" / split).mkdir(parents=True)
        (root / "labels" / split).mkdir(parents=True)
        (root / "auto_labels" / split).mkdir(parents=True)
        for i in range(n if split == "train" else 4):
            cv2.imwrite(str(root / "images" / split / f"{i}.jpg"), rng.integers(0, 255, (size, size, 3), np.uint8))
            boxes, scores = [], []
            for c in range(3):
                h = 0.16 / np.sqrt(ASPECTS[c])
                w = h * ASPECTS[c]
                boxes.append([0.25 + 0.25 * c, 0.5, w, h])
                s = np.full(3, 0.05 + 0.01 * i, np.float32)
                s[c] = 0.9 - 0.02 * i  # each box its own vector, class c on top
                scores.append(s)
            lines = "".join(f"{int(np.argmax(s))} {b[0]:.6f} {b[1]:.6f} {b[2]:.6f} {b[3]:.6f}\n"
                            for b, s in zip(boxes, scores))
            (root / "labels" / split / f"{i}.txt").write_text(lines)
            np.savez(root / "auto_labels" / split / f"{i}.npz", boxes=np.array(boxes, np.float32),
                     scores=np.array(scores, np.float16))
    (root / "auto_labels" / "train" / "3.npz").unlink()  # one image without auto labels: pseudo labels, one-hot
    data = root / "data.yaml"
    data.write_text(yaml.safe_dump({"path": str(root), "train": "images/train", "val": "images/val", "names": NAMES}))
    return data


def test_scores_stay_with_their_boxes_through_mosaic_and_flips(tmp_path):
    # the auto labels hold the same boxes, in the same order, as the txt labels: with the same random seeds the plain
    # dataset and the soft one must make the same boxes, and each soft row must carry its own box's score vector
    from yolov5_coteach.compat import YOLODataset, build_yolo_dataset, get_cfg

    make_auto_labelled(tmp_path / "d")
    cfg = get_cfg(overrides={"imgsz": 96, "mosaic": 1.0, "fliplr": 0.5, "flipud": 0.5, "degrees": 10.0,
                             "translate": 0.2, "scale": 0.5, "mixup": 0.5})
    info = {"names": NAMES, "nc": 3, "channels": 3}
    plain = build_yolo_dataset(cfg, str(tmp_path / "d" / "images" / "train"), 4, info, mode="train")
    ds = SoftLabelDataset.from_dataset(build_yolo_dataset(cfg, str(tmp_path / "d" / "images" / "train"), 4, info,
                                                          mode="train"))
    assert type(plain) is YOLODataset and len(ds.auto) == 11 and ds.auto_missing == 1
    vectors = {}  # class -> every score vector of that class in the auto labels (one per box)
    for boxes, scores in ds.auto.values():
        for sc in scores:
            vectors.setdefault(int(sc.argmax()), []).append(sc)
    n_rows = 0
    for i in range(len(ds)):
        random.seed(i), np.random.seed(i)
        ref = plain[i]
        random.seed(i), np.random.seed(i)
        s = ds[i]
        cls = s["cls"]
        assert cls.shape[1] == 4 and torch.allclose(s["bboxes"], ref["bboxes"])  # same boxes, same order
        assert torch.equal(cls[:, 0], ref["cls"].view(-1))  # each row's class is its box's class
        assert torch.equal(cls[:, 0].long(), cls[:, 1:].argmax(1))  # the columns moved together
        for row in cls:
            c, sc = int(row[0]), row[1:].numpy()
            # a real auto-label vector of this class (a one-hot row only for the image without auto labels)
            assert any(np.allclose(sc, v, atol=1e-3) for v in vectors[c]) or np.allclose(sc, np.eye(3)[c])
        n_rows += len(cls)
    assert n_rows > 30
    batch = split_soft_scores(SoftLabelDataset.collate_fn([ds[i] for i in range(4)]), 3)
    assert batch["cls"].shape[1] == 1 and batch["soft_scores"].shape == (batch["cls"].shape[0], 3)


def test_empty_image_collates_with_scored_ones():
    a = {"cls": torch.zeros(0, 1), "bboxes": torch.zeros(0, 4), "batch_idx": torch.zeros(0), "img": torch.zeros(3, 8, 8)}
    b = {"cls": torch.tensor([[1.0, 0.2, 0.7, 0.1]]), "bboxes": torch.rand(1, 4), "batch_idx": torch.zeros(1),
         "img": torch.zeros(3, 8, 8)}
    out = SoftLabelDataset.collate_fn([a, b])
    assert out["cls"].shape == (1, 4) and out["batch_idx"].tolist() == [1.0]


@pytest.mark.slow
def test_soft_mode_trains_one_model_on_the_auto_labels(tmp_path):
    from yolov5_coteach import CoTeachTrainer

    data = make_auto_labelled(tmp_path / "d")
    t = CoTeachTrainer(overrides={"model": "yolov5n.yaml", "data": str(data), "epochs": 1, "imgsz": 64, "batch": 4,
                                  "device": "cpu", "workers": 0, "plots": False, "project": str(tmp_path),
                                  "name": "soft", "coteach_mode": "soft", "soft_min_score": 0.2})
    seen = []
    prep = t.preprocess_batch

    def spy(batch):
        out = prep(batch)
        seen.append(out["soft_scores"])
        return out

    t.preprocess_batch = spy
    t.train()
    assert not t.has_peer and t.best.is_file() and not (t.save_dir / "weights" / "best_g.pt").exists()
    assert isinstance(t.train_loader.dataset, SoftLabelDataset)
    scores = torch.cat(seen)
    assert ((scores > 0.2) & (scores < 1.0)).any()  # real soft scores reached the loss, not only one-hot rows
    shutil.rmtree(tmp_path / "d")


def test_soft_mode_without_any_auto_labels_names_the_folder(tmp_path, tiny_demo):
    from yolov5_coteach.compat import build_yolo_dataset, get_cfg

    ds = build_yolo_dataset(get_cfg(overrides={"imgsz": 64}), str(tiny_demo.parent / "demo" / "images" / "train"), 4,
                            {"names": NAMES, "nc": 3, "channels": 3}, mode="train")
    with pytest.raises(FileNotFoundError, match="auto_labels"):
        SoftLabelDataset.from_dataset(ds)
