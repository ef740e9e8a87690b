"""The model's own limits, beside the effect library: how much of the held-out gap a part of
the model would close at a finer resolution (the light's lobes) or without one of its
assumptions (a distant light), with everything else fixed. These are not effects of the
library (a clean synthetic capture lit by a high-resolution map, or in a room, has them),
so they take no part in the verdict; the report lists them so that a gap no effect
explains is not left unexplained.

``light_resolution``: the fitted light is a few SG lobes (128 by default, 18 degrees
apart). A polished object reflects its surroundings sharply, and a light that cannot hold
that detail leaves the highlights wrong in every view alike. The image is linear in the
light, so a finer light is a linear least-squares problem in the lobe amplitudes of a
fixed basis (:class:`invrender.diagnose.buffers.LightProbe`): fitted on the training
views' sampled pixels (least absolute deviations with a ridge, its weight chosen by two-fold
cross-validation over the training views), scored on the held-out views' (their scoring
checkerboard half), and compared with a plain per-channel gain fitted the same way.

``light_parallax``: the fitted light is distant, the same along a direction from every
surface point. A room near the object is seen from each point in other directions. The
whole light is refitted from scratch on the same basis at infinity and on spheres about the
object (:func:`invrender.light.sg.proxy_sphere_lobes`), and the sphere that predicts the
held-out views best is compared with the distant refit on the same pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .effects import Context, channel_gain, floor_l1
from .effects.base import _irls_l1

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


def refit_whole_light(ctx: Context, probe) -> dict:
    """The whole light refitted from scratch on *probe*'s basis (not added to the fitted
    one; :func:`score_probe` with ``whole``) on the training views' sampled pixels: the L1 of
    the refit and of the base model on the held-out views' scored pixels and on the training
    pixels. *probe* may be rendered with another material or a near-field basis than the
    buffers' (:func:`invrender.diagnose.buffers.render_light_probe`), asking whether that
    model, with its best light, would explain the photos. Held-out scoring: the run's own
    capture only (its held-out views); another capture is cross-fitted and has no single
    training set, so it raises ``ValueError``."""
    if ctx.split.cross_fitted:
        raise ValueError("refit_whole_light scores the run's own capture on its held-out views; "
                         "this capture is cross-fitted (another capture than the run's)")
    sc = score_probe(ctx, probe, whole=True)
    if sc is None:
        raise ValueError("refit_whole_light: none of the probe's sampled pixels is held out")
    v, y, x, R, photo, base = probe_samples(ctx, probe)
    train = np.isin(v, ctx.split.train)
    return {"heldout_l1_base": float(sc.e_base.mean()), "heldout_l1_refit": float(sc.e_light.mean()),
            "train_l1_base": float(np.abs(photo[train] - base[train]).mean()),
            "train_l1_refit": float(np.abs(photo[train] - predict_light_change(R[train], sc.amplitudes[0])).mean()),
            "ridge": sc.ridge[0], "radius": probe.radius}


@dataclass
class ProbeScore:
    """A finer light fitted on a probe's training pixels, scored on its held-out ones."""

    v: np.ndarray
    y: np.ndarray
    x: np.ndarray
    """``[n]`` the probe's sampled pixels inside the analysis domain."""
    scored: np.ndarray
    """``[n]`` bool: scored (held out, or cross-fitted, and off the fit's block)."""
    e_base: np.ndarray
    e_light: np.ndarray
    e_gain: np.ndarray
    """``[n_scored]`` mean-over-channels |photo - prediction| of the base model, with the
    finer light added, with a per-channel gain instead."""
    ridge: list
    """The ridge weight chosen in each fold."""
    amplitudes: list
    """``[J, 3]`` the fitted lobe amplitudes of each fold: the change added to the fitted
    light, or with ``whole`` the whole light."""


def score_probe(ctx: Context, probe, whole: bool = False) -> ProbeScore | None:
    """:func:`fit_finer_light` on *probe*'s training pixels of each fold (the run's held-out
    views, or cross-fitting on another capture), scored on the fold's held-out pixels; None
    when no sampled pixel is scored. *whole*: the probe's light replaces the fitted one
    (fitted to the photos) instead of being added to it (fitted to the residual)."""
    split = ctx.split
    v, y, x, R, photo, base = probe_samples(ctx, probe)
    folds = split.folds() if split.cross_fitted else [split]
    pred_light = np.full_like(base, np.nan)
    pred_gain = np.full_like(base, np.nan)
    mus, amps = [], []
    for f in folds:
        train = np.isin(v, f.train)
        scored = np.isin(v, f.held) & ~split.fit_block[y, x]
        if not train.any() or not scored.any():
            continue
        kept = 0.0 if whole else base
        a, mu = fit_finer_light(R[train], (photo - kept)[train], v[train])
        mus.append(mu)
        amps.append(a)
        pred_light[scored] = (kept + predict_light_change(R, a))[scored]
        pred_gain[scored] = base[scored] * channel_gain(base[train], photo[train])
    scored = np.isfinite(pred_light).all(-1)
    if not scored.any():
        return None
    return ProbeScore(v, y, x, scored, np.abs(photo - base).mean(-1)[scored],
                      np.abs(photo - pred_light).mean(-1)[scored], np.abs(photo - pred_gain).mean(-1)[scored], mus,
                      amps)


def _floor_l1(ctx: Context, sc: ProbeScore) -> float:
    """The noise floor's mean absolute error on the scored pixels (as the effects' floor)."""
    return floor_l1(ctx, ctx.base[sc.v, sc.y, sc.x][sc.scored].astype(np.float64))


def _pixel_se(ctx: Context, sc: ProbeScore, diff: np.ndarray) -> float:
    """Standard error of the mean of *diff* ``[n_scored]`` over the scored pixels, from
    8 x 8 pixel blocks (:func:`invrender.diagnose.core._paired_se`)."""
    from .core import _paired_se

    img = np.zeros(ctx.buf.coverage.shape)
    mask = np.zeros(img.shape, bool)
    img[sc.v[sc.scored], sc.y[sc.scored], sc.x[sc.scored]] = diff
    mask[sc.v[sc.scored], sc.y[sc.scored], sc.x[sc.scored]] = True
    return _paired_se(img, mask)


def light_resolution(ctx: Context, gap_region: np.ndarray | None = None, probe=None) -> dict | None:
    """How much of the held-out gap, on the probe's sampled pixels, a finer light closes (the
    module's docstring); None when the buffers hold no :class:`LightProbe` or no sampled
    pixel is held out. *probe*: another :class:`LightProbe` than the buffers' (rendered for
    the same run and capture), such as a near-field basis."""
    probe = ctx.buf.light_probe if probe is None else probe
    if probe is None or not len(probe.pixels):
        return None
    sc = score_probe(ctx, probe)
    return None if sc is None else _resolution_figures(ctx, probe, sc, gap_region)


def _resolution_figures(ctx: Context, probe, sc: ProbeScore, gap_region: np.ndarray | None) -> dict:
    v, y, x = sc.v, sc.y, sc.x
    e0, e_light, e_gain = sc.e_base, sc.e_light, sc.e_gain
    floor = _floor_l1(ctx, sc)
    denom = max(float(e0.mean()) - floor, 1e-12)
    out = {
        "lobes": int(probe.response.shape[1]), "lobe_sharpness": float(probe.lobes.sharpness[0]),
        "radius": probe.radius,
        "pixels_sampled": int(len(v)), "pixels_scored": int(sc.scored.sum()), "ridge": sc.ridge,
        "l1_before": float(e0.mean()), "l1_gain": float(e_gain.mean()), "l1_after": float(e_light.mean()),
        "floor_l1": floor,
        "gap_closed": float((e0.mean() - e_light.mean()) / denom),
        "gain_gap_closed": float((e0.mean() - e_gain.mean()) / denom),
        "beyond_gain_gap_closed": float((e_gain.mean() - e_light.mean()) / denom),
        "beyond_gain_se": float(_pixel_se(ctx, sc, e_gain - e_light) / denom),
        "region_gap_closed": None,
        # how sharply the fitted BRDF can reflect a finer light at all
        "roughness_median": float(np.median(ctx.buf.roughness[v, y, x])),
        "metallic_median": float(np.median(ctx.buf.metallic[v, y, x])),
    }
    if gap_region is not None:
        reg = gap_region[v, y, x][sc.scored]
        if reg.sum() >= 16:
            rd = max(float(e0[reg].mean()) - floor, 1e-12)
            out["region_gap_closed"] = float((e0[reg].mean() - e_light[reg].mean()) / rd)
            out["region_pixels"] = int(reg.sum())
    return out


def light_parallax(ctx: Context, gap_region: np.ndarray | None = None) -> dict | None:
    """The distant-light limit: is the light the object sees at a finite distance? The whole
    light refitted from scratch on the probe's basis (:func:`score_probe` with ``whole``)
    at infinity and on spheres about the object (``ModelBuffers.parallax_probes``, one per
    radius of :attr:`~invrender.diagnose.core.DiagnoseConfig.parallax_radii`, normalised
    frame: the object's bounding sphere has radius 1). A room close to the object is seen
    from each surface point in other directions, which no distant light holds however fine;
    the refit on the sphere nearest the room then predicts the held-out views best.
    Reported: per radius the held-out L1 and gap closed of the refit; ``best_radius``;
    ``beyond_distant_gap_closed``, what the best sphere closes beyond the distant refit on
    the same pixels, with its block standard error ``beyond_distant_se``; the distant
    refit's own gap closed (about 0: the refitted basis reproduces the fitted light). None
    without the probes. The whole refit, not a light added to the fitted one: an added near
    light cannot cancel the fitted light's parallax-free part, and the radius it prefers
    is not the room's (on a room 4 radii away it closed most at 2)."""
    probes = [p for p in (ctx.buf.parallax_probes or []) if len(p.pixels)]
    distant = ctx.buf.light_probe
    if not probes or distant is None or not len(distant.pixels):
        return None
    far = score_probe(ctx, distant, whole=True)
    if far is None:
        return None
    floor = _floor_l1(ctx, far)
    e0 = float(far.e_base.mean())
    denom = max(e0 - floor, 1e-12)
    reg = None
    if gap_region is not None:
        reg = gap_region[far.v, far.y, far.x][far.scored]
        reg = reg if reg.sum() >= 16 else None

    def region_closed(e):
        if reg is None:
            return None
        return float((far.e_base[reg].mean() - e[reg].mean()) / max(float(far.e_base[reg].mean()) - floor, 1e-12))

    rows, scores = [], []
    for p in probes:
        if not np.array_equal(p.pixels, distant.pixels):
            raise ValueError("the near-field probes must sample the distant probe's pixels (same run, same interior)")
        sc = score_probe(ctx, p, whole=True)
        if sc is None:
            continue
        rows.append({"radius": p.radius, "l1_after": float(sc.e_light.mean()),
                     "gap_closed": float((e0 - sc.e_light.mean()) / denom), "region_gap_closed": region_closed(sc.e_light),
                     "ridge": sc.ridge})
        scores.append(sc)
    if not rows:
        return None
    k = int(np.argmin([r["l1_after"] for r in rows]))
    diff = far.e_light - scores[k].e_light
    return {"lobes": int(distant.response.shape[1]), "pixels_scored": int(far.scored.sum()),
            "l1_before": e0, "floor_l1": floor, "radii": rows,
            "distant_l1_after": float(far.e_light.mean()), "distant_gap_closed": float((e0 - far.e_light.mean()) / denom),
            "best_radius": rows[k]["radius"], "best_gap_closed": rows[k]["gap_closed"],
            "best_region_gap_closed": rows[k]["region_gap_closed"],
            "beyond_distant_gap_closed": float(diff.mean() / denom),
            "beyond_distant_se": float(_pixel_se(ctx, far, diff) / denom)}


__all__ = ["RIDGE_GRID", "ProbeScore", "fit_finer_light", "fit_finer_light_channel", "light_parallax",
           "light_resolution", "predict_light_change", "probe_samples", "refit_whole_light", "score_probe"]
