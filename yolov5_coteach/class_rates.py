"""A forget rate per class, scaled by how confidently the pair detects the class (beyond the paper, issue 12).

The small-loss ranking can only tell a noisy box from a clean one where the models have learned the class: on the
demo the pair's median confidence on its labelled person boxes is 0.19-0.29 against 0.62-0.85 for cars and signs,
the review drops clean persons as often as noisy ones (18-22 %), and per-object co-teaching leaves the person class
under plain training. With ``class_rates: confidence`` each class's share of the drops is scaled by its
*detectability*: the median, over the previous epoch's readings, of the probability both models give the labelled
class at their best positive on each labelled box, over the largest such median of any class. The most confident
class keeps the full forget rate; a class the pair barely detects loses almost none of its boxes.

A median is read, not a mean, so a class's noisy boxes (which the pair does not confirm) move it only once they are
half of the class. Everything here is a pure tensor function; the criterion keeps the histogram, the trainer turns it
into scales at each epoch start.

``class_rates: known`` (session 53) reads the same ratio as a gate, not as the share itself: a class under
``KNOWN_RAMP[0]`` of the top class's median keeps every box, one over ``KNOWN_RAMP[1]`` loses its full share, linear in
between. ``confidence`` still thins a half-learned class by its ratio (persons on the demo keep 40 % of their drops,
while signs at 0.84-0.90 lose 10-16 % of theirs, their hallucinations among them); the gate spares a class the pair
has not learned whole and leaves a learned one untouched.
"""

from __future__ import annotations

import torch

BINS = 100  # histogram bins over [0, 1] of the pair's probability of the labelled class
MIN_READINGS = 20  # fewer readings of a class in an epoch: its scale stays 1 (too few for a median)
KNOWN_RAMP = (0.5, 0.75)  # class_rates=known: ratios to the top class's median at which a class's share is 0 and 1


def add_readings(hist: torch.Tensor, classes: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    """Add one reading per box (its labelled class, the pair's probability of it) to a (C, bins) histogram, in place.

    Classes outside ``[0, C)`` are ignored; probabilities are clipped to [0, 1].

    Examples:
        >>> h = add_readings(torch.zeros(2, 4), torch.tensor([0, 0, 1]), torch.tensor([0.1, 0.9, 1.0]))
        >>> h.tolist()
        [[1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]
    """
    c, bins = hist.shape
    classes = classes.long().reshape(-1).to(hist.device)
    conf = conf.detach().float().reshape(-1).to(hist.device)
    ok = (classes >= 0) & (classes < c) & ~conf.isnan()
    b = (conf[ok].clamp(0, 1) * bins).long().clamp(max=bins - 1)
    hist.view(-1).index_add_(0, classes[ok] * bins + b, torch.ones_like(b, dtype=hist.dtype))
    return hist


def histogram_medians(hist: torch.Tensor) -> torch.Tensor:
    """(C,) median of each class's readings from its (C, bins) histogram over [0, 1], interpolated within the bin;
    NaN for a class without readings.

    Examples:
        >>> histogram_medians(torch.tensor([[0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 3.0]])).tolist()
        [0.5, nan, 0.8333333134651184]
    """
    hist = hist.float()
    c, bins = hist.shape
    n = hist.sum(1)
    cum = hist.cumsum(1)
    half = (n / 2)[:, None]
    idx = (cum < half).sum(1).clamp(max=bins - 1)  # the first bin whose cumulative count reaches half
    before = torch.where(idx > 0, cum.gather(1, (idx - 1).clamp(min=0)[:, None])[:, 0], torch.zeros_like(n))
    inside = hist.gather(1, idx[:, None])[:, 0]
    frac = ((n / 2 - before) / inside.clamp(min=1e-12)).clamp(0, 1)
    med = (idx.float() + frac) / bins
    return torch.where(n > 0, med, torch.full_like(med, float("nan")))


def detectability_scales(hist: torch.Tensor, min_readings: int = MIN_READINGS,
                          ramp: tuple[float, float] | None = None) -> torch.Tensor:
    """(C,) each class's share of its drops: its median over the largest median of the classes with at least
    ``min_readings`` readings; 1 for a class with fewer (and for every class when none has enough). With ``ramp``
    ``(lo, hi)`` the ratio ``q`` becomes ``clamp((q − lo) / (hi − lo), 0, 1)`` (``class_rates: known``).

    Examples:
        >>> h = torch.zeros(3, 10)
        >>> h[0, 8], h[1, 2], h[2, 0] = 30, 30, 5  # class 0 read at ~0.85, class 1 at ~0.25, class 2 five times
        >>> [round(v, 3) for v in detectability_scales(h).tolist()]
        [1.0, 0.294, 1.0]
        >>> h[1, 2], h[1, 5] = 0, 30  # class 1 now read at ~0.55: 0.647 of class 0, (0.647 - 0.5) / 0.25 under the gate
        >>> [round(v, 3) for v in detectability_scales(h, ramp=KNOWN_RAMP).tolist()]
        [1.0, 0.588, 1.0]
    """
    med = histogram_medians(hist)
    enough = hist.sum(1) >= min_readings
    scales = torch.ones_like(med)
    if not enough.any():
        return scales
    top = med[enough].max().clamp(min=1e-12)
    q = med[enough] / top
    if ramp is not None:
        lo, hi = ramp
        q = (q - lo) / max(hi - lo, 1e-12)
    scales[enough] = q.clamp(0, 1)
    return scales


__all__ = ["BINS", "KNOWN_RAMP", "MIN_READINGS", "add_readings", "detectability_scales", "histogram_medians"]
