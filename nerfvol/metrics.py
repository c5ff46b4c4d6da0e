"""Image and geometry metrics against exact ground truth (numpy in, Python floats out).

- ``psnr``: ``-10 log10(MSE)`` for images in [0, 1] (data range 1).
- ``ssim``: scikit-image's structural similarity (Gaussian-free 7x7 window, colour channels
  averaged), data range 1.
- ``rmse``: root-mean-square error, used for depth (world units) and opacity.
- ``near_both``: the pixels of an image close to two kinds of pixel at once (an edge between
  them), for the depth split at the silhouette and the edges of ``data.opaque_surfaces``.
"""

from __future__ import annotations

import numpy as np


def mse(pred, target) -> float:
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.shape != target.shape:
        raise ValueError(f"prediction {pred.shape} and target {target.shape} shapes differ")
    return float(np.mean((pred - target) ** 2))


def psnr(pred, target) -> float:
    """Peak signal-to-noise ratio in dB for data range 1 (inf for identical images)."""
    return psnr_from_mse(mse(pred, target))


def psnr_from_mse(m: float) -> float:
    return float("inf") if m == 0 else float(-10.0 * np.log10(m))


def ssim(pred, target) -> float:
    """Mean SSIM of two ``[H, W, 3]`` images in [0, 1] (scikit-image, data_range=1)."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.ndim != 3:
        raise ValueError(
            f"ssim needs two [H, W, C] images of one shape, got {pred.shape} and {target.shape}"
        )
    # Imported here: scikit-image's metrics pull in scipy.ndimage (0.3-0.5 s), which a job
    # that never evaluates should not pay at start-up.
    from skimage.metrics import structural_similarity

    win = min(7, *pred.shape[:2])
    win -= 1 - win % 2  # odd window no larger than the image
    return float(structural_similarity(pred, target, channel_axis=-1, data_range=1.0, win_size=win))


def rmse(pred, target) -> float:
    return float(np.sqrt(mse(pred, target)))


def near_both(a, b, px: int = 1) -> np.ndarray:
    """Boolean ``[..., H, W]``: the pixels that have a pixel of mask ``a`` and one of mask
    ``b`` within ``px`` pixels (a ``2 px + 1`` square over the last two axes, an image's rows
    and columns, clipped at its border; no neighbourhood across views of a stack). Masks of
    fewer than two axes have no neighbourhood: all False."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"near_both: masks {a.shape} and {b.shape} differ in shape")
    if a.ndim < 2:
        return np.zeros(a.shape, bool)
    from scipy import ndimage

    size = (1,) * (a.ndim - 2) + (2 * px + 1,) * 2

    def near(m):
        return ndimage.maximum_filter(m, size=size, mode="constant", cval=False)

    return near(a) & near(b)
