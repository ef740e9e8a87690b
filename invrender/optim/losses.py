"""Losses of the geometry fit (IDR): L1 colour (sRGB values) on hits inside the mask, the
mask loss on the minimal-SDF points of the other rays, and the eikonal regulariser. All return Dr.Jit Floats
(size 1), normalised by the number of rays in the batch as IDR does."""

from __future__ import annotations

from ..variant import jit


def rgb_l1(rgb_hit, target_hit, weight_hit, n_rays: int):
    """Sum of |rgb - target| over hit rays, weighted (mask), divided by the batch size."""
    import drjit as dr

    d = dr.abs(rgb_hit - target_hit)
    return dr.sum((d[0] + d[1] + d[2]) * weight_hit) / (3.0 * n_rays)


def mask_loss(sdf_values, target_mask, alpha, n_rays: int):
    """IDR's mask loss: BCE(sigmoid(-alpha f), mask) / alpha, summed, divided by the batch size.

    ``sdf_values``: f at the hit (rays the network hits but the mask rejects) or at the
    minimal-SDF point (rays the network misses); ``alpha``: opaque Float (schedule)."""
    import drjit as dr

    logit = -alpha * sdf_values
    # numerically stable BCE with logits: max(l,0) - l*y + log(1 + exp(-|l|))
    y = dr.select(target_mask, 1.0, 0.0)
    bce = dr.maximum(logit, 0.0) - logit * y + dr.log(1.0 + dr.exp(-dr.abs(logit)))
    return dr.sum(bce) / (alpha * n_rays)


def mean(x):
    """``dr.mean(x)`` with the count as an opaque value: ``dr.mean`` puts 1 / N into the
    kernel as a literal, and N (hits, sample points) changes every step."""
    import drjit as dr

    return dr.sum(x) / opaque(dr.width(x))


def eikonal_loss(gradient):
    """Mean of (|grad f| - 1)^2 over the sample points."""
    import drjit as dr

    return mean(dr.square(dr.norm(gradient) - 1.0))


def scalar(x) -> float:
    """Read a Dr.Jit scalar (forces evaluation: call it only every ``log_every`` steps)."""
    import numpy as np

    return float(np.array(x).ravel()[0])


def opaque(value: float):
    """A Float scalar that enters kernels as a parameter, not a literal (no recompiles)."""
    import drjit as dr

    return dr.opaque(jit().Float, value)
