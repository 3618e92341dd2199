"""``results.png`` of a co-teaching run: f and g on shared axes, the forget rate and kept shares, the noise probe.

Drawn with matplotlib's bundled DejaVu font, so nothing is downloaded; ``plots=False`` (``--no-plots``) skips it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def pair_panels(columns: list[str]) -> list[tuple[str, list[tuple[str, str]]]]:
    """Panels to draw from a ``results.csv`` header: ``[(title, [(column, legend label), ...]), ...]``.

    f's column ``train/box_loss`` pairs with g's ``train/g_box_loss``, ``metrics/mAP50(B)`` with
    ``metrics_g/mAP50(B)``; ``train/rate`` shares a panel with ``train/keep_f``/``keep_g``; each noise-probe
    quantity ``noise/X_f`` with ``noise/X_g``. Columns missing from the header are left out.

    Examples:
        >>> pair_panels(["epoch", "train/box_loss", "train/g_box_loss"])
        [('train/box_loss', [('train/box_loss', 'f'), ('train/g_box_loss', 'g')])]
    """
    cols = [c.strip() for c in columns]
    have = set(cols)
    panels = []
    for c in cols:
        if c.startswith(("train/", "val/")) and c.endswith("loss") and "/g_" not in c:
            split, name = c.split("/", 1)
            panels.append((c, [(c, "f"), (f"{split}/g_{name}", "g")]))
        elif c.startswith("metrics/"):
            panels.append((c, [(c, "f"), ("metrics_g/" + c[len("metrics/"):], "g")]))
        elif c.startswith("noise/") and c.endswith("_f"):
            panels.append((c[:-2], [(c, "f"), (c[:-2] + "_g", "g")]))
    if "train/rate" in have:
        panels.append(("forget rate / kept share", [("train/rate", "rate r_e"), ("train/keep_f", "kept f"),
                                                    ("train/keep_g", "kept g")]))
    return [(t, [(c, lab) for c, lab in lines if c in have]) for t, lines in panels]


def plot_pair_results(csv_file: str | Path, out: str | Path | None = None) -> Path:
    """Draw ``results.png`` next to ``csv_file`` (or at ``out``) and return its path."""
    import matplotlib

    matplotlib.use("Agg")  # no display needed
    import matplotlib.pyplot as plt
    import pandas as pd

    csv_file = Path(csv_file)
    df = pd.read_csv(csv_file)
    df.columns = [c.strip() for c in df.columns]
    panels = pair_panels(list(df.columns))
    n = max(len(panels), 1)
    ncol = min(5, n)
    nrow = int(np.ceil(n / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.6 * nrow), squeeze=False, tight_layout=True)
    x = df["epoch"].to_numpy() if "epoch" in df else np.arange(1, len(df) + 1)
    for ax, (title, lines) in zip(axes.ravel(), panels):
        for c, lab in lines:
            ax.plot(x, df[c].to_numpy(dtype=float), marker=".", linewidth=1.5, label=lab)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    out = Path(out) if out else csv_file.with_name("results.png")
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
