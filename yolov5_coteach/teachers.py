"""Open-vocabulary teachers behind one small interface: text prompts in, scored boxes out.

``load_teacher(model_dir, …)`` picks the teacher from the checkpoint's ``config.json`` (``model_type``):

- ``owlv2``: OWLv2 (the paper's). Images are padded bottom/right to a square; boxes are normalised to that square.
  The text queries are encoded once; ``skip_padding`` runs the vision tower on the image's patches only.
- ``owlvit``: OWL-ViT v1. Images are resized to the model's square (no padding); boxes are normalised to the image.
  No objectness head: the objectness column holds the best class score.
- ``grounding-dino``: Grounding DINO. The prompts are joined into one caption (``"a car . a van ."``); a prompt's
  logit is the max over its tokens (as transformers' post-processing does per token); boxes are normalised to the
  image. Text and image are fused inside the model, so the caption is encoded with every batch.

Every teacher returns, per image, ``(boxes (P, 4) pixel xyxy clipped to the image, prompt_logits (P, Q),
objectness (P,))``; the labeller aggregates the prompts into classes (``labeller.aggregate_class_scores``).
Each family mirrors the transformers 5.x calls it uses (``image_embedder``/``class_predictor``/``box_predictor`` for
OWL, the model's forward for Grounding DINO).
"""

from __future__ import annotations

import numpy as np
import torch

FAMILIES = ("owlv2", "owlvit", "grounding-dino")


def teacher_family(model_dir: str) -> str:
    """The teacher family of a checkpoint (local folder or hub id), from its config's ``model_type``."""
    from transformers import AutoConfig

    mt = AutoConfig.from_pretrained(model_dir).model_type
    if mt not in FAMILIES:
        raise ValueError(f"{model_dir}: model_type {mt!r} is not a supported teacher; supported: {FAMILIES}")
    return mt


def boxes_to_pixels(cxcywh: torch.Tensor, w: int, h: int, square: bool = True) -> torch.Tensor:
    """Normalised cxcywh boxes → clipped pixel xyxy of a w×h image.

    ``square``: normalised to the bottom/right-padded square of side ``max(w, h)`` (OWLv2: one scale by ``max(w, h)``,
    applied exactly once); else normalised to the image itself (OWL-ViT v1, Grounding DINO: x by w, y by h).

    Examples:
        >>> boxes_to_pixels(torch.tensor([[0.5, 0.25, 0.2, 0.1]]), 200, 100)  # square side 200
        tensor([[ 80.,  40., 120.,  60.]])
        >>> boxes_to_pixels(torch.tensor([[0.5, 0.5, 0.2, 0.2]]), 200, 100, square=False)
        tensor([[ 80.,  40., 120.,  60.]])
    """
    sx, sy = (float(max(w, h)),) * 2 if square else (float(w), float(h))
    cx, cy, bw, bh = cxcywh.float().unbind(-1)
    x1, x2 = (cx - bw / 2) * sx, (cx + bw / 2) * sx
    y1, y2 = (cy - bh / 2) * sy, (cy + bh / 2) * sy
    return torch.stack([x1.clamp(0, w), y1.clamp(0, h), x2.clamp(0, w), y2.clamp(0, h)], -1)


class OwlTeacher:
    """OWLv2 or OWL-ViT v1 with the text queries encoded once and the image processor on the device."""

    def __init__(self, model_dir: str, family: str, device: torch.device, dtype: torch.dtype, quantize: str = "none",
                 compile: bool = False):
        """Load processor and model with ``from_pretrained``."""
        import transformers as T

        self.family = family
        proc_cls, model_cls, self.tower = {
            "owlv2": (T.Owlv2Processor, T.Owlv2ForObjectDetection, "owlv2"),
            "owlvit": (T.OwlViTProcessor, T.OwlViTForObjectDetection, "owlvit"),
        }[family]
        self.square = family == "owlv2"  # OWLv2 pads to a square; OWL-ViT v1 resizes (boxes relative to the image)
        self.device, self.dtype = device, dtype
        self.processor = proc_cls.from_pretrained(model_dir)
        model = model_cls.from_pretrained(model_dir, dtype=dtype).eval()
        if quantize == "int8":
            model = torch.ao.quantization.quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)
        self.model = model.to(device)
        if compile:
            tower = getattr(self.model, self.tower)
            tower.vision_model = torch.compile(tower.vision_model)
        self.query_embeds = None

    @torch.no_grad()
    def encode_prompts(self, texts: list[str]) -> None:
        """Text embeddings of all prompts, once."""
        tok = self.processor.tokenizer(texts, padding="max_length", truncation=True, return_tensors="pt")
        out = getattr(self.model, self.tower).get_text_features(input_ids=tok["input_ids"].to(self.device),
                                                               attention_mask=tok["attention_mask"].to(self.device))
        self.query_embeds = getattr(out, "pooler_output", out)

    @torch.no_grad()
    def predict(self, images: list[np.ndarray], skip_padding: bool = False):
        """Per image ``(boxes pixel xyxy, prompt logits (P, Q), objectness (P,))``."""
        from .labeller import image_features_cropped, image_patch_grid

        tens = [torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).to(self.device) for im in images]
        pv = self.processor.image_processor(images=tens, return_tensors="pt", device=str(self.device))["pixel_values"]
        pv = pv.to(self.device, self.dtype)
        if skip_padding:
            if not self.square:
                raise ValueError("--skip-padding needs a teacher that pads to a square (OWLv2)")
            side, patch = pv.shape[-1], self.model.config.vision_config.patch_size
            rows, cols = image_patch_grid([im.shape[:2] for im in images], side, patch)
            feats, boxes = image_features_cropped(self.model, pv, rows, cols)
        else:
            fmap, _ = self.model.image_embedder(pixel_values=pv)
            feats = fmap.flatten(1, 2)  # (B, P, D)
            boxes = self.model.box_predictor(feats, fmap)  # (B, P, 4) normalised cxcywh
        q = self.query_embeds.to(feats.dtype)[None].expand(len(images), -1, -1)
        logits, _ = self.model.class_predictor(feats, q, None)  # (B, P, Q)
        logits = logits.float()
        if hasattr(self.model, "objectness_predictor"):
            obj = self.model.objectness_predictor(feats).float().sigmoid()
        else:  # OWL-ViT v1 has no objectness head
            obj = logits.sigmoid().max(-1).values
        out = []
        for i, im in enumerate(images):
            h, w = im.shape[:2]
            out.append((boxes_to_pixels(boxes[i].float(), w, h, self.square).cpu(), logits[i].cpu(), obj[i].cpu()))
        return out


class GroundingDinoTeacher:
    """Grounding DINO: all prompts in one caption, a prompt's logit the max over its tokens."""

    square = False

    def __init__(self, model_dir: str, device: torch.device, dtype: torch.dtype, quantize: str = "none",
                 compile: bool = False):
        """Load processor and model with ``from_pretrained`` (``quantize``/``compile`` are not offered for it)."""
        from transformers import AutoProcessor, GroundingDinoForObjectDetection

        if quantize != "none" or compile:
            raise ValueError("Grounding DINO: --quantize and --compile are not supported")
        self.family = "grounding-dino"
        self.device, self.dtype = device, dtype
        self.processor = AutoProcessor.from_pretrained(model_dir)
        self.model = GroundingDinoForObjectDetection.from_pretrained(model_dir, dtype=dtype).eval().to(device)
        self.caption, self.token_prompt = None, None

    def encode_prompts(self, texts: list[str]) -> None:
        """The caption ``"p1 . p2 . …"`` and, for each of its tokens, the prompt it belongs to (-1: none)."""
        if any("." in t for t in texts):
            raise ValueError("Grounding DINO prompts must not contain '.' (it separates the phrases of the caption)")
        self.caption = " . ".join(t.strip() for t in texts) + " ."
        enc = self.processor.tokenizer(self.caption, return_offsets_mapping=True)
        spans, start = [], 0
        for t in texts:
            spans.append((start, start + len(t.strip())))
            start += len(t.strip()) + 3  # " . "
        tp = []
        for a, b in enc["offset_mapping"]:
            tp.append(next((k for k, (s, e) in enumerate(spans) if b > a and a >= s and b <= e), -1))
        self.token_prompt = torch.tensor(tp, dtype=torch.long)
        self.n_prompts = len(texts)

    @torch.no_grad()
    def predict(self, images: list[np.ndarray], skip_padding: bool = False):
        """Per image ``(boxes pixel xyxy, prompt logits (P, Q), objectness (P,))``."""
        if skip_padding:
            raise ValueError("--skip-padding needs a teacher that pads to a square (OWLv2)")
        inp = self.processor(images=list(images), text=[self.caption] * len(images), return_tensors="pt")
        inp = {k: (v.to(self.device, self.dtype) if v.is_floating_point() else v.to(self.device)) for k, v in inp.items()}
        out = self.model(**inp)
        lt = out.logits.float()[..., : len(self.token_prompt)]  # (B, Q, L) per token
        tp = self.token_prompt.to(lt.device)
        logits = torch.full((*lt.shape[:2], self.n_prompts), -1e4, device=lt.device)
        for k in range(self.n_prompts):  # a prompt's logit: the max over its tokens
            logits[..., k] = lt[..., tp == k].amax(-1)
        res = []
        for i, im in enumerate(images):
            h, w = im.shape[:2]
            b = boxes_to_pixels(out.pred_boxes[i].float(), w, h, square=False)
            res.append((b.cpu(), logits[i].cpu(), lt[i].sigmoid().amax(-1).cpu()))
        return res


def load_teacher(model_dir: str, device: torch.device, dtype: torch.dtype, quantize: str = "none",
                 compile: bool = False):
    """The teacher of ``model_dir``, chosen by its config (``owlv2``, ``owlvit``, ``grounding-dino``)."""
    fam = teacher_family(model_dir)
    if fam == "grounding-dino":
        return GroundingDinoTeacher(model_dir, device, dtype, quantize, compile)
    return OwlTeacher(model_dir, fam, device, dtype, quantize, compile)
