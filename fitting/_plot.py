"""Target / fit / residual figure."""

from __future__ import annotations

import numpy as np

from diffphong._colour import srgb_encode


def plot_fit(target, fitted, path, title: str | None = None, overwrite: bool = True) -> None:
    """Save a PNG with the target, the fitted render and their signed residual side by side.

    Images are shown sRGB-encoded; the residual is the mean over channels of
    ``fit - target`` on a symmetric diverging colour scale. The file is written
    atomically (:func:`~diffphong._files.write_atomic`; ``overwrite``: replace an existing
    file): ``savefig`` to the path itself had left a partial plot under its final name
    when interrupted (Ctrl-C) or failing midway, and had truncated the earlier one.
    """
    import io
    import os

    import matplotlib

    from diffphong._files import write_atomic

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
    buffer = io.BytesIO()
    try:  # (the type from the name's extension, as savefig(path) had chosen it)
        fig.savefig(buffer, dpi=110, format=os.path.splitext(os.fspath(path))[1][1:] or None)
    finally:
        plt.close(fig)
    write_atomic(path, buffer.getvalue(), overwrite)
