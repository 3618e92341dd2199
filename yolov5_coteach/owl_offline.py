"""Teacher checkpoints that need no hub (OWLv2, OWL-ViT v1, Grounding DINO): random weights + a tokenizer made here, saved with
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


def save_random_owlvit(d: str | Path, image_size: int = 64, seed: int = 0) -> Path:
    """Save a tiny randomly initialised OWL-ViT v1 (2-layer, 32-wide) with the in-memory CLIP tokenizer to ``d``."""
    import torch
    from transformers import OwlViTConfig, OwlViTForObjectDetection, OwlViTImageProcessor, OwlViTProcessor

    d = Path(d)
    if (d / "config.json").exists():
        return d
    tok = clip_byte_tokenizer()
    size = {"height": image_size, "width": image_size}
    proc = OwlViTProcessor(image_processor=OwlViTImageProcessor(size=size, crop_size=size), tokenizer=tok)
    ids = dict(pad_token_id=0, bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id)
    cfg = OwlViTConfig(text_config=dict(vocab_size=len(tok), max_position_embeddings=16, **TINY, **ids),
                       vision_config=dict(image_size=image_size, patch_size=16, **TINY), projection_dim=32)
    torch.manual_seed(seed)
    OwlViTForObjectDetection(cfg).eval().save_pretrained(d)
    proc.save_pretrained(d)
    return d


def save_random_grounding_dino(d: str | Path, words=(), seed: int = 0) -> Path:
    """Save a tiny randomly initialised Grounding DINO (Swin 16-wide, BERT 1-layer, 20 queries) and a word-level BERT
    tokenizer over ``words`` (plus '.') to ``d``."""
    import torch
    from transformers import (
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        SwinConfig,
    )

    d = Path(d)
    if (d / "config.json").exists():
        return d
    d.mkdir(parents=True, exist_ok=True)
    vocab = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", *dict.fromkeys(w.lower() for w in words)]
    (d / "vocab.txt").write_text("\n".join(vocab) + "\n")
    tok = BertTokenizerFast(vocab_file=str(d / "vocab.txt"), do_lower_case=True)
    proc = GroundingDinoProcessor(image_processor=GroundingDinoImageProcessor(
        size={"shortest_edge": 64, "longest_edge": 128}), tokenizer=tok)
    swin = SwinConfig(image_size=64, embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=4,
                      out_indices=[2, 3, 4])
    bert = BertConfig(vocab_size=len(vocab), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                      intermediate_size=32, max_position_embeddings=64)
    cfg = GroundingDinoConfig(backbone_config=swin, text_config=bert, d_model=32, encoder_layers=1, decoder_layers=2,
                              encoder_attention_heads=2, decoder_attention_heads=2, encoder_ffn_dim=32,
                              decoder_ffn_dim=32, num_queries=20, num_feature_levels=4, encoder_n_points=2,
                              decoder_n_points=2, max_text_len=32)
    torch.manual_seed(seed)
    GroundingDinoForObjectDetection(cfg).eval().save_pretrained(d)
    proc.save_pretrained(d)
    return d
