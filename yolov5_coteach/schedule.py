"""Forget-rate schedule of co-teaching (the paper's Algorithm 1, line "r_e = r̂·min(e/T_k, 1)")."""

from __future__ import annotations

import math


def forget_rate(epoch: int, noise_rate: float, ramp_epochs: int) -> float:
    """Forget rate ``r_e = r̂ · min(1, e / T_k)`` for 1-based epoch ``e``.

    Args:
        epoch (int): Epoch index counted from 1, as in the paper. Epoch 0 (before training) gives 0.
        noise_rate (float): Estimated noise rate r̂ in [0, 1).
        ramp_epochs (int): T_k, epochs over which the rate ramps linearly from 0 to r̂. 0 means no ramp.

    Returns:
        (float): The share of positives to drop in this epoch.

    Examples:
        >>> forget_rate(75, 0.2, 150)
        0.1
    """
    if not 0.0 <= noise_rate < 1.0:
        raise ValueError(f"noise_rate must be in [0, 1), got {noise_rate}")
    if ramp_epochs < 0:
        raise ValueError(f"ramp_epochs must be >= 0, got {ramp_epochs}")
    if epoch <= 0:
        return 0.0
    if ramp_epochs == 0:
        return float(noise_rate)
    return float(noise_rate) * min(1.0, epoch / ramp_epochs)


def num_keep(n_pos: int, rate: float) -> int:
    """Number of positives to keep, ``k = ceil((1 − r_e) · N_pos)`` (the paper rounds up).

    The product is rounded to 9 decimals before ``ceil`` so that float error (``0.8 * 10 = 8.000000000000002``)
    does not keep one sample too many.

    Args:
        n_pos (int): Number of candidates (positive anchors, objects or images) in the mini-batch.
        rate (float): Forget rate r_e in [0, 1).

    Returns:
        (int): k, in [min(1, n_pos), n_pos]; at least one candidate is kept whenever there is one.

    Examples:
        >>> num_keep(10, 0.25)
        8
    """
    if n_pos <= 0:
        return 0
    k = math.ceil(round((1.0 - rate) * n_pos, 9))
    return max(1, min(n_pos, k))


def estimate_noise_rate(loss, iters: int = 200, eps: float = 1e-6) -> float:
    """Estimate r̂ from per-object losses: the weight of the high-loss component of a 2-Gaussian mixture on log loss.

    The DivideMix-style reading of small-loss selection: clean and noisy boxes form two modes of the loss
    distribution; EM on ``log(loss)`` (losses are skewed, their logs much less so) fits both, and the share of the
    component with the larger mean estimates the noise rate.

    Args:
        loss (array-like): (N,) non-negative per-object losses (e.g. the peer's ``l_sel`` of every train box); NaNs
            are ignored.
        iters (int): EM iterations.
        eps (float): Added before the log.

    Returns:
        (float): Estimated noise rate in [0, 1]; 0.0 with fewer than 10 losses.

    Examples:
        >>> import numpy as np
        >>> x = np.r_[np.full(70, 0.01), np.full(30, 1.0)]
        >>> round(estimate_noise_rate(x), 2)
        0.3
    """
    import numpy as np

    x = np.asarray(loss, dtype=float)
    fit = fit_two_gaussians(np.log(x[~np.isnan(x)] + eps), iters)
    if fit is None:  # too few losses, or no spread at all (one mode: nothing stands out as noise)
        return 0.0
    pi, mu, _ = fit
    return float(pi[int(np.argmax(mu))])


def fit_two_gaussians(x, iters: int = 200):
    """EM for a 2-component 1-D Gaussian mixture: ``(weights, means, variances)``, each (2,), or None (< 10 values or
    no spread)."""
    import numpy as np

    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size < 10:
        return None
    mu = np.quantile(x, [0.25, 0.75])
    if mu[1] - mu[0] < 1e-12:
        return None
    var = np.full(2, max(x.var(), 1e-6))
    pi = np.array([0.5, 0.5])
    for _ in range(iters):
        logp = -0.5 * ((x[:, None] - mu) ** 2 / var + np.log(2 * np.pi * var)) + np.log(pi)
        logp -= logp.max(1, keepdims=True)
        resp = np.exp(logp)
        resp /= resp.sum(1, keepdims=True)
        nk = resp.sum(0) + 1e-12
        pi = nk / nk.sum()
        mu = (resp * x[:, None]).sum(0) / nk
        var = np.maximum((resp * (x[:, None] - mu) ** 2).sum(0) / nk, 1e-6)
    return pi, mu, var


# rate_cap=mixture on the selection memory's means: the cap grows from 0 at Ashman's D = 1 (heavily overlapping modes,
# no visible second one) to the high mode's full weight at D = 2 (the bimodality bar). Measured on the demo's final
# memories (issue 12): clean labels D 0.61 / 0.87 (f / g), noisy profiles 1.54 – 3.05.
MEMORY_SEPARATION = (1.0, 2.0)


def mixture_separation(loss, eps: float = 1e-6) -> tuple[float, float]:
    """``(D, w)`` of a 2-Gaussian mixture on ``log(loss)``: Ashman's separation of its modes
    ``D = |μ1 − μ2| / sqrt((σ1² + σ2²) / 2)`` and the weight of the high-loss mode; ``(0, 0)`` when there is nothing to
    fit (< 10 finite values or no spread).

    Examples:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> d, w = mixture_separation(np.r_[rng.lognormal(-4, 0.3, 800), rng.lognormal(0, 0.3, 200)])
        >>> d > 10, round(w, 2)
        (True, 0.2)
    """
    import numpy as np

    x = np.asarray(loss, dtype=float)
    fit = fit_two_gaussians(np.log(x[np.isfinite(x)] + eps))
    if fit is None:
        return 0.0, 0.0
    pi, mu, var = fit
    return float(abs(mu[1] - mu[0]) / np.sqrt((var[0] + var[1]) / 2)), float(pi[int(np.argmax(mu))])


def mixture_cap(loss, min_separation: float = 2.0, full_separation: float | None = None, eps: float = 1e-6) -> float:
    """Forget-rate cap from selection scores: the share of the high-loss mode, if there is one.

    A 2-Gaussian mixture is fitted to ``log(loss)`` (``mixture_separation``); when its modes are separated (Ashman's
    ``D ≥ min_separation``; D > 2 is the usual bimodality bar) the cap is the high mode's weight, else 0: when the
    boxes the peer would drop do not look different from the kept ones, dropping them removes supervision and buys
    nothing (issue 15), so nothing is dropped. With ``full_separation`` the cap instead grows linearly from 0 at
    ``min_separation`` to the full weight at ``full_separation`` (no jump from 0 to the weight when D wavers around
    one bar). Beyond the paper (r̂ is set by hand there).

    Examples:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> two = np.r_[rng.lognormal(-4, 0.3, 800), rng.lognormal(0, 0.3, 200)]
        >>> round(mixture_cap(two), 2), mixture_cap(rng.lognormal(-2, 0.5, 1000))
        (0.2, 0.0)
    """
    return separation_cap(*mixture_separation(loss, eps), min_separation, full_separation)


def separation_cap(d: float, w: float, min_separation: float = 2.0, full_separation: float | None = None) -> float:
    """``mixture_cap`` from a fitted ``(D, w)`` (``mixture_separation``).

    Examples:
        >>> separation_cap(1.5, 0.4), separation_cap(1.5, 0.4, 1.0, 2.0), separation_cap(2.5, 0.4, 1.0, 2.0)
        (0.0, 0.2, 0.4)
    """
    if full_separation is None:
        return w if d >= min_separation else 0.0
    if full_separation <= min_separation:
        raise ValueError(f"full_separation ({full_separation}) must be above min_separation ({min_separation})")
    return w * min(1.0, max(0.0, (d - min_separation) / (full_separation - min_separation)))
