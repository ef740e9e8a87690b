"""Resampling a ViewSet to a lower resolution, images, masks and intrinsics together.

Integer factors average ``f x f`` pixel blocks (a box filter: the exact pixel-area average
of the photo); a target width uses scikit-image's anti-aliased resize. Masks are resampled
as coverage and thresholded at 0.5. Intrinsics follow the OpenCV pixel-centre convention:
``c' = (c + 0.5) s - 0.5`` and ``f' = f s`` for a scale ``s`` = new / old size.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InvRenderError
from .viewset import ViewSet


def block_mean(a: np.ndarray, f: int) -> np.ndarray:
    """Average f x f blocks of ``[n, H, W, ...]`` (H, W cropped to multiples of f)."""
    n, h, w = a.shape[:3]
    h2, w2 = h // f, w // f
    a = a[:, : h2 * f, : w2 * f]
    return a.reshape(n, h2, f, w2, f, *a.shape[3:]).mean(axis=(2, 4))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics ``[..., 3, 3]`` for an image scaled by (sx, sy) (OpenCV pixel centres)."""
    K = np.array(K, np.float64, copy=True)
    K[..., 0, 0] *= sx
    K[..., 0, 1] *= sx
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 1] *= sy
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def resample_viewset(vs: ViewSet, downscale: int | None = None, res: int | None = None) -> ViewSet:
    """*vs* at ``1/downscale`` of its size, or at width *res* (aspect kept). Neither: *vs*."""
    if downscale and res:
        raise InvRenderError("give either --downscale or --res, not both")
    h, w = vs.resolution
    if downscale and downscale > 1:
        f = int(downscale)
        if h // f < 4 or w // f < 4:
            raise InvRenderError(f"--downscale {f} leaves less than 4 pixels of a {w}x{h} image")
        images = block_mean(vs.images, f).astype(np.float32)
        cover = block_mean(vs.masks.astype(np.float32), f)
        s = 1.0 / f
        K = scale_intrinsics(vs.K, s, s)
    elif res and res != w:
        from skimage.transform import resize

        new_w = int(res)
        new_h = max(1, int(round(h * new_w / w)))
        images = np.stack([resize(im, (new_h, new_w), order=1, anti_aliasing=True) for im in vs.images]).astype(np.float32)
        cover = np.stack([resize(m.astype(np.float32), (new_h, new_w), order=1, anti_aliasing=True) for m in vs.masks])
        K = scale_intrinsics(vs.K, new_w / w, new_h / h)
    else:
        return vs
    return dataclasses.replace(vs, images=images, masks=cover >= 0.5, K=K,
                               K_files=vs.K.copy() if vs.K_files is None else vs.K_files)
