"""Shared helper: a full-size OWLv2-base/16 at 960 px with random weights, saved locally (no hub access)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def make_owlv2_base(d: Path, image_size: int = 960) -> Path:
    """Save an OWLv2-base-patch16 architecture (random weights) and an in-memory CLIP tokenizer to ``d``."""
    import torch
    from tokenizers import pre_tokenizers
    from transformers import CLIPTokenizer, Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessor, Owlv2Processor

    d = Path(d)
    if (d / "config.json").exists():
        return d
    bl = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {"!": 0}
    for c in bl:
        vocab.setdefault(c, len(vocab))
    for c in bl:
        vocab[c + "</w>"] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    tok = CLIPTokenizer(vocab=vocab, merges=[], pad_token="!", model_max_length=16)
    proc = Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": image_size, "width": image_size}),
                          tokenizer=tok)
    cfg = Owlv2Config(text_config=dict(pad_token_id=0, bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id),
                      vision_config=dict(image_size=image_size, patch_size=16))  # base: 768 wide, 12 layers
    torch.manual_seed(0)
    Owlv2ForObjectDetection(cfg).eval().save_pretrained(d)
    proc.save_pretrained(d)
    return d


def driving_frames(n: int, w: int = 1242, h: int = 375, seed: int = 0) -> list[np.ndarray]:
    """KITTI-sized synthetic RGB frames (the demo's scene generator, stretched)."""
    import cv2

    from yolov5_coteach.demo import make_scene

    rng = np.random.default_rng(seed)
    return [cv2.resize(make_scene(rng, 256)[0], (w, h))[..., ::-1].copy() for _ in range(n)]
