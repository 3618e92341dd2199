"""Offline, isolated Ultralytics for every test (set before ultralytics is imported)."""

import os
import tempfile

_cfg = tempfile.mkdtemp(prefix="yolo_cfg_")
os.environ.setdefault("YOLO_CONFIG_DIR", _cfg)
os.environ.setdefault("YOLO_OFFLINE", "1")
os.environ.setdefault("YOLO_AUTOINSTALL", "0")
os.environ.setdefault("ULTRALYTICS_SKIP_REQUIREMENTS_CHECKS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("YOLO_VERBOSE", "False")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(2)


@pytest.fixture(scope="session")
def tiny_demo(tmp_path_factory):
    """A tiny generated demo dataset and its data yaml (16 train / 8 val images, 64 px)."""
    import yaml

    from yolov5_coteach.demo import NAMES, make_demo

    root = tmp_path_factory.mktemp("demo")
    make_demo(root / "demo", n_train=16, n_val=8, size=64, seed=0)
    data = {"path": str(root / "demo"), "train": "images/train", "val": "images/val", "names": NAMES}
    p = root / "demo.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture(scope="session")
def tiny_owlv2(tmp_path_factory):
    """A tiny randomly initialised OWLv2 + in-memory CLIP tokenizer saved to disk: the real from_pretrained path."""
    from tokenizers import pre_tokenizers
    from transformers import CLIPTokenizer, Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessor, Owlv2Processor

    d = tmp_path_factory.mktemp("owlv2")
    bl = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {"!": 0}  # pad "!" = 0 like the real tokenizer; BOS must not be 0, EOS must be the highest id
    for c in bl:
        vocab.setdefault(c, len(vocab))
    for c in bl:
        vocab[c + "</w>"] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    tok = CLIPTokenizer(vocab=vocab, merges=[], pad_token="!", model_max_length=16)
    proc = Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": 64, "width": 64}), tokenizer=tok)
    cfg = Owlv2Config(
        text_config=dict(vocab_size=len(vocab), hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                         num_attention_heads=4, max_position_embeddings=16, pad_token_id=0,
                         bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id),
        vision_config=dict(image_size=64, patch_size=16, hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                           num_attention_heads=4),
        projection_dim=32)
    torch.manual_seed(0)
    Owlv2ForObjectDetection(cfg).eval().save_pretrained(d)
    proc.save_pretrained(d)
    return d
