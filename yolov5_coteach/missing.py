"""Missed objects as a positive-unlabelled problem: the background term's bias, taken out of the targets.

Pseudo labels miss objects. Every missed object is background to the detector's loss, so a class whose labels
miss a share ``m`` of its objects is taught, on each kind of image region that holds one of its objects, "object"
``1 − m`` of the time and "background" ``m`` of the time. With binary cross-entropy on logits (gradient
``p − t``) the score such a region is pulled to is ``(1 − m)·t`` instead of ``t``: the class's every object is
scored lower against the same background, which is what ranks its detections under false positives.

Positive-unlabelled learning (du Plessis et al., NeurIPS 2014; Kiryo et al., "Positive-Unlabeled Learning with
Non-Negative Risk Estimator", NeurIPS 2017; for detection, Yang et al., "Object Detection as a Positive-Unlabeled
Problem", BMVC 2020) removes the bias without knowing which regions the missed objects are: under the usual
assumption that the missed objects are like the labelled ones, their number is ``m / (1 − m)`` per labelled one, so
the unbiased risk adds ``m / (1 − m)`` times each labelled positive's "object" loss and subtracts as much of its
"background" loss (the share of the background term the missed objects make up). For BCE on logits
(``ℓ(z, t) = softplus(z) − t·z``) the positive's three terms sum to one BCE with a larger target::

    (1 + k)·ℓ(z, t) − k·ℓ(z, 0) = ℓ(z, (1 + k)·t) = ℓ(z, t / (1 − m)),    k = m / (1 − m)

so the correction is a change of the positive targets only; the background term stays as it is. Above 1 that
target would push a logit up without bound (the reason Kiryo et al. clip the risk), so ``unbiased_targets`` caps
it at 1: exact for targets up to ``1 − m``, a harder target above. The rate ``m`` is the user's prior
(``--miss-rate``, like the forget rate's r̂), never read from the labels' noise sidecar.
"""

from __future__ import annotations

import torch


def unbiased_targets(targets: torch.Tensor, miss_rate: float) -> torch.Tensor:
    """The BCE targets of the positives for labels that miss ``miss_rate`` of the objects: ``min(1, t / (1 − m))``.

    Zero targets (background, and a positive's other classes) stay zero, so the whole target tensor of a loss can be
    passed. ``miss_rate`` 0 returns ``targets`` itself.

    >>> unbiased_targets(torch.tensor([0.0, 0.35, 0.7, 0.9]), 0.3)
    tensor([0.0000, 0.5000, 1.0000, 1.0000])
    """
    if miss_rate == 0:
        return targets
    return (targets / (1.0 - miss_rate)).clamp(max=1.0)
