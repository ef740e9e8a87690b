"""The model's own limits, beside the effect library: how much of the held-out gap a part of
the model would close at a finer resolution, with everything else fixed. These are not
effects of the capture (a clean synthetic capture lit by a high-resolution map has them
too), so they take no part in the verdict; the report lists them so that a gap no effect
explains is not left unexplained.

``light_resolution``: the fitted light is a few SG lobes (128 by default, 18 degrees
apart). A polished object reflects its surroundings sharply, and a light that cannot hold
that detail leaves the highlights wrong in every view alike. The image is linear in the
light, so a finer light is a linear least-squares problem in the lobe amplitudes of a
fixed basis (:class:`invrender.diagnose.buffers.LightProbe`): fitted on the training
views' sampled pixels (least absolute deviations with a ridge, its weight chosen by two-fold
cross-validation over the training views), scored on the held-out views' (their scoring
checkerboard half), and compared with a plain per-channel gain fitted the same way.
"""

from __future__ import annotations

import numpy as np

from .effects import Context, _irls_l1, channel_gain, floor_variance

RIDGE_GRID = (1e-3, 1e-2, 1e-1, 1.0)
"""Candidate ridge weights, relative to the mean diagonal of the (weighted) normal matrix."""
IRLS_ITERS = 6
"""Reweighting passes of the least-absolute-deviations fit."""


def fit_finer_light_channel(A: np.ndarray, y: np.ndarray, mu: float, iters: int = IRLS_ITERS) -> np.ndarray:
    """``[J]`` amplitudes minimising ``sum |A a - y| + ridge`` for one colour channel (*A*
    ``[n, J]``): least absolute deviations, as the diagnosis scores, by reweighted ridge
    regression with ``lam = mu mean(diag(A^T W A))``. An L2 fit follows the few pixels with
    the largest error (a missed highlight) and lifts the light everywhere else."""
    A32 = np.ascontiguousarray(A, np.float32)

    def solve(_, yy, w):
        Aw = A32 * w.astype(np.float32)[:, None]
        gram = (Aw.T @ A32).astype(np.float64)
        lam = mu * max(float(np.trace(gram)) / len(gram), 1e-20)
        return np.linalg.solve(gram + lam * np.eye(len(gram)), (Aw.T @ yy.astype(np.float32)).astype(np.float64))

    return _irls_l1(A32, y, iters, solve)


def _fit(R: np.ndarray, r: np.ndarray, mu: float) -> np.ndarray:
    return np.stack([fit_finer_light_channel(R[:, :, c], r[:, c], mu) for c in range(3)], -1)


def fit_finer_light(R: np.ndarray, r: np.ndarray, groups: np.ndarray) -> tuple[np.ndarray, float]:
    """(amplitudes ``[J, 3]``, ridge weight) of the light change that best explains the
    residual *r* ``[n, 3]`` from the responses *R* ``[n, J, 3]``: the ridge weight of
    :data:`RIDGE_GRID` with the smallest L1 error when fitted on one half of *groups* (the
    rows' views, halved by parity) and scored on the other, both ways; then fitted on all."""
    halves = [np.isin(groups, np.unique(groups)[k::2]) for k in range(2)]
    err = np.zeros(len(RIDGE_GRID))
    if all(h.any() and (~h).any() for h in halves):
        for h in halves:
            for k, mu in enumerate(RIDGE_GRID):
                err[k] += np.abs(r[h] - predict_light_change(R[h], _fit(R[~h], r[~h], mu))).sum()
    mu = RIDGE_GRID[int(np.argmin(err))] if err.any() else RIDGE_GRID[-1]
    return _fit(R, r, mu), mu


def probe_samples(ctx: Context, probe) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The *probe*'s sampled pixels inside the analysis domain: (view, row, column ``[n]``,
    responses ``[n, J, 3]``, photo ``[n, 3]``, the model's image ``ctx.base`` ``[n, 3]``)."""
    v, y, x = probe.pixels.T
    keep = ctx.split.domain[v, y, x]
    v, y, x = v[keep], y[keep], x[keep]
    return (v, y, x, probe.response[keep], ctx.buf.photo[v, y, x].astype(np.float64),
            ctx.base[v, y, x].astype(np.float64))


def predict_light_change(R: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``[n, 3]`` the radiance added by amplitudes *a* ``[J, 3]`` of lobes whose responses are *R*."""
    return np.einsum("njc,jc->nc", R, a)


def light_resolution(ctx: Context, gap_region: np.ndarray | None = None) -> dict | None:
    """How much of the held-out gap, on the probe's sampled pixels, a finer light closes (the
    module's docstring); None when the buffers hold no :class:`LightProbe` or no sampled
    pixel is held out."""
    from .core import _paired_se

    probe = ctx.buf.light_probe
    if probe is None or not len(probe.pixels):
        return None
    split = ctx.split
    v, y, x, R, photo, base = probe_samples(ctx, probe)
    folds = split.folds() if split.cross_fitted else [split]
    pred_light = np.full_like(base, np.nan)
    pred_gain = np.full_like(base, np.nan)
    mus = []
    for f in folds:
        train = np.isin(v, f.train)
        scored = np.isin(v, f.held) & ~split.fit_block[y, x]
        if not train.any() or not scored.any():
            continue
        a, mu = fit_finer_light(R[train], photo[train] - base[train], v[train])
        mus.append(mu)
        pred_light[scored] = base[scored] + predict_light_change(R[scored], a)
        g = channel_gain(base[train], photo[train])
        pred_gain[scored] = base[scored] * g
    scored = np.isfinite(pred_light).all(-1)
    if not scored.any():
        return None
    e0 = np.abs(photo - base).mean(-1)[scored]
    e_light = np.abs(photo - pred_light).mean(-1)[scored]
    e_gain = np.abs(photo - pred_gain).mean(-1)[scored]
    floor = float(np.sqrt(2 / np.pi * floor_variance(ctx, base[scored])).mean())
    denom = max(float(e0.mean()) - floor, 1e-12)

    def paired_se(diff):
        img = np.zeros(ctx.buf.coverage.shape)
        mask = np.zeros(img.shape, bool)
        img[v[scored], y[scored], x[scored]] = diff
        mask[v[scored], y[scored], x[scored]] = True
        return _paired_se(img, mask)

    out = {
        "lobes": int(probe.response.shape[1]), "lobe_sharpness": float(probe.lobes.sharpness[0]),
        "pixels_sampled": int(len(v)), "pixels_scored": int(scored.sum()), "ridge": mus,
        "l1_before": float(e0.mean()), "l1_gain": float(e_gain.mean()), "l1_after": float(e_light.mean()),
        "floor_l1": floor,
        "gap_closed": float((e0.mean() - e_light.mean()) / denom),
        "gain_gap_closed": float((e0.mean() - e_gain.mean()) / denom),
        "beyond_gain_gap_closed": float((e_gain.mean() - e_light.mean()) / denom),
        "beyond_gain_se": float(paired_se(e_gain - e_light) / denom),
        "region_gap_closed": None,
        # how sharply the fitted BRDF can reflect a finer light at all
        "roughness_median": float(np.median(ctx.buf.roughness[v, y, x])),
        "metallic_median": float(np.median(ctx.buf.metallic[v, y, x])),
    }
    if gap_region is not None:
        reg = gap_region[v, y, x][scored]
        if reg.sum() >= 16:
            rd = max(float(e0[reg].mean()) - floor, 1e-12)
            out["region_gap_closed"] = float((e0[reg].mean() - e_light[reg].mean()) / rd)
            out["region_pixels"] = int(reg.sum())
    return out


__all__ = ["RIDGE_GRID", "fit_finer_light", "fit_finer_light_channel", "light_resolution", "predict_light_change",
           "probe_samples"]
