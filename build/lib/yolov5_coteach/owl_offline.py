"""An OWLv2 checkpoint that needs no hub: random weights + an in-memory CLIP tokenizer, saved with
``save_pretrained`` so the labeller loads it through its real ``from_pretrained`` path (tests, benchmarks)."""

from __future__ import annotations

from pathlib import Path

TINY = dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4)


def clip_byte_tokenizer(max_length: int = 16):
    """A CLIP tokenizer over the 256 byte symbols (no merges), built in memory.

    The pad token ``!`` is id 0 as in OWLv2's tokenizer; BOS is not 0 (a query starting with id 0 is masked) and EOS
    has the highest id (text pooling takes ``input_ids.argmax(-1)``).
    """
    from tokenizers import pre_tokenizers
    from transformers import CLIPTokenizer

    bl = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {"!": 0}
    for c in bl:
        vocab.setdefault(c, len(vocab))
    for c in bl:
        vocab[c + "</w>"] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[], pad_token="!", model_max_length=max_length)


def save_random_owlv2(d: str | Path, image_size: int = 64, tiny: bool = True, seed: int = 0) -> Path:
    """Save a randomly initialised OWLv2 (``tiny``: 2-layer, 32-wide; else the base/16 architecture) to ``d``."""
    import torch
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessor, Owlv2Processor

    d = Path(d)
    if (d / "config.json").exists():
        return d
    tok = clip_byte_tokenizer()
    proc = Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": image_size, "width": image_size}),
                          tokenizer=tok)
    ids = dict(pad_token_id=0, bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id)
    text = dict(vocab_size=len(tok), max_position_embeddings=16, **TINY, **ids) if tiny else ids
    vision = dict(image_size=image_size, patch_size=16, **(TINY if tiny else {}))
    cfg = Owlv2Config(text_config=text, vision_config=vision, **({"projection_dim": 32} if tiny else {}))
    torch.manual_seed(seed)
    Owlv2ForObjectDetection(cfg).eval().save_pretrained(d)
    proc.save_pretrained(d)
    return d
