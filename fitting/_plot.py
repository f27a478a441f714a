"""Target / fit / residual figure."""

from __future__ import annotations

import numpy as np

from diffphong._colour import srgb_encode


def plot_fit(target, fitted, path, title: str | None = None) -> None:
    """Save a PNG with the target, the fitted render and their signed residual side by side.

    Images are shown sRGB-encoded; the residual is the mean over channels of
    ``fit - target`` on a symmetric diverging colour scale.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    target = np.asarray(target, dtype=np.float64)
    fitted = np.asarray(fitted, dtype=np.float64)
    res = (fitted - target).mean(axis=-1)
    lim = float(np.nanmax(np.abs(res))) or 1e-12
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.8), constrained_layout=True)
    for ax, img, name in zip(axes[:2], (target, fitted), ("target", "fit")):
        ax.imshow(srgb_encode(np.clip(img, 0.0, 1.0)), interpolation="nearest")
        ax.set_title(name)
        ax.axis("off")
    im = axes[2].imshow(res, cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest")
    axes[2].set_title("residual (fit - target)")
    axes[2].axis("off")
    fig.colorbar(im, ax=axes[2], shrink=0.85)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
