"""Mutual learning between the two peers (``mutual``, beyond the paper; issue 12).

Co-teaching makes each model learn from the labels its peer trusts; mutual learning also makes it learn from the
peer itself: each model's predictions are pulled toward the peer's (detached) predictions at every anchor, as in
deep mutual learning (Zhang et al., CVPR 2018) and the co-regularisation of JoCoR (Wei et al., CVPR 2020). Two models
trained on the same noisy labels err partly independently (the mean of the pair's outputs is 0.03–0.05 mAP50-95 better
than either on the demo), and a label's error is one the peer has not fitted yet: a missed object the peer already
scores is no longer pushed fully to background, a loose box's edges are pulled toward where the peer places them.

The terms are KL divergences, zero where the two models agree:

- ``bernoulli_kl``: per logit, ``KL(Bern(σ(y)) ‖ Bern(σ(x)))`` for the model's logit ``x`` and the peer's ``y`` (class
  scores, objectness); its gradient in ``x`` is ``σ(x) − σ(y)``, the gradient of a BCE toward the peer's probability.
- ``categorical_kl``: per distribution, ``KL(softmax(y) ‖ softmax(x))`` (the anchor-free head's box-edge distributions).

Each loss family sums them like its own loss (``AnchorFreeLoss.mutual_loss``, ``AnchorLoss.mutual_loss``); the
criterion adds them with weight ``mutual`` × the forget-rate ramp (a peer is not worth copying in epoch 1).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _peer(logits: torch.Tensor, peer_logits: torch.Tensor) -> torch.Tensor:
    """The peer's logits, detached and in the model's dtype; refused when the two models' outputs differ in shape."""
    if logits.shape != peer_logits.shape:
        raise ValueError(f"mutual: the peers' predictions differ in shape, {tuple(logits.shape)} vs "
                         f"{tuple(peer_logits.shape)} (mutual learning needs two models of the same architecture)")
    return peer_logits.detach().to(logits.dtype)


def bernoulli_kl(logits: torch.Tensor, peer_logits: torch.Tensor) -> torch.Tensor:
    """Elementwise ``KL(Bern(σ(peer)) ‖ Bern(σ(logits)))``; the peer side is detached.

    >>> x = torch.tensor([0.0, 2.0]); y = torch.tensor([0.0, 0.0])
    >>> [round(v, 4) for v in bernoulli_kl(x, y).tolist()]  # equal: 0; σ(2) = 0.8808 vs 0.5: ln(.5/.8808)/2 + ln(.5/.1192)/2
    [0.0, 0.4338]
    """
    y = _peer(logits, peer_logits)
    q = y.sigmoid()
    return F.binary_cross_entropy_with_logits(logits, q, reduction="none") - F.binary_cross_entropy_with_logits(
        y, q, reduction="none")


def categorical_kl(logits: torch.Tensor, peer_logits: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """``KL(softmax(peer) ‖ softmax(logits))`` along ``dim``; the peer side is detached.

    >>> x = torch.tensor([[0.0, 0.0]]); y = torch.tensor([[0.0, 2.0]])
    >>> round(float(categorical_kl(x, y)), 4)  # p = (0.1192, 0.8808) against q = (0.5, 0.5): Σ p ln(p / q)
    0.3278
    """
    lp = _peer(logits, peer_logits).log_softmax(dim)
    return (lp.exp() * (lp - logits.log_softmax(dim))).sum(dim)
