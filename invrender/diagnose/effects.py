"""The effect library: for each unmodelled effect, (a) a signature statistic computed from
the residual and (b) a model extension with its own fitted parameters.

Every extension predicts the whole image of every view; parameters shared by all views are
fitted on the training views, per-view parameters on each view's fit pixels (see
:class:`invrender.diagnose.where.Split`). Extensions act on the model's *object layer*
``O = coverage x radiance``; the image is ``O + (1 - coverage) x background``. Each also
refits a per-channel gain of the object layer (the brief light/material refit: the
albedo-light scale is the part of the material a new effect shifts first); the diagnosis
measures each against that refit alone (``scale_refit``, :func:`invrender.diagnose.core.analyse`).

Signatures are dimensionless where possible (correlations, fractions of explained
residual) and each has a threshold above which the effect is *supported*; the thresholds
are module constants with their reasoning beside them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .buffers import PROBE_ANISOTROPIC, ModelBuffers
from ..nn import array3f
from .where import NoiseModel, Split, fit_noise, image_radius, kmeans_labels, luminance, quantisation_variance

EFFECT_NAMES = ["interreflection", "shadowing", "exposure", "white_balance", "tone_curve", "vignetting",
                "defocus", "noise", "subsurface", "anisotropy", "near_light", "pose_error"]

CORRELATION_SUPPORT = 0.15
"""A residual-vs-predicted-change correlation above this supports an effect: with >= 10^4
pixels, chance correlations are below 0.02, so 0.15 means the predicted pattern is really
in the residual (and not only a coincidence of a few pixels)."""


@dataclass
class Context:
    buf: ModelBuffers
    split: Split
    nominal_noise: float
    """Relative noise (std / signal) a nominal capture may have (part of the floor)."""
    nominal_shot: float
    """Shot-like noise variance per unit radiance a nominal capture may have (part of the floor)."""
    layers: object = None
    """:class:`invrender.diagnose.pathtraced.PathTracedLayers` for all views, or None."""
    shadow_fn: Callable | None = None
    """``(p_norm [N, 3], dir [N, 3], dist [N]) -> bool [N]`` occluded; None: no shadow rays."""
    shadows_modelled: bool = True
    cache: dict = field(default_factory=dict)

    @property
    def cov(self):
        return self.buf.coverage[..., None]

    @property
    def obj(self) -> np.ndarray:
        """``[V, H, W, 3]`` the base object layer ``coverage x radiance``."""
        if "obj" not in self.cache:
            self.cache["obj"] = self.cov * self.buf.radiance
        return self.cache["obj"]

    def image(self, obj: np.ndarray, coverage: np.ndarray | None = None) -> np.ndarray:
        cov = self.cov if coverage is None else coverage[..., None]
        return obj + (1.0 - cov) * self.buf.background

    @property
    def base(self) -> np.ndarray:
        if "base" not in self.cache:
            self.cache["base"] = self.image(self.obj)
        return self.cache["base"]

    @property
    def residual(self) -> np.ndarray:
        """``[V, H, W, 3]`` photo - base (linear)."""
        if "residual" not in self.cache:
            self.cache["residual"] = self.buf.photo - self.base
        return self.cache["residual"]

    @property
    def target_obj(self) -> np.ndarray:
        """What the object layer should be: photo - (1 - coverage) x background."""
        return self.buf.photo - (1.0 - self.cov) * self.buf.background


SPLIT_FREE_CACHE = ("obj", "base", "residual", "interior", "blur_stack", "view_directions", "pose_grid", "pose_rays")
"""Keys of ``Context.cache`` that do not depend on the split (everything else is fitted on
its training pixels and must not be shared between the folds of a cross-fitted split)."""


def fold_context(ctx: Context, split: Split) -> Context:
    """*ctx* with another split (a fold of :meth:`Split.folds`): the split-free cache shared,
    the rest of it its own."""
    import dataclasses

    return dataclasses.replace(ctx, split=split, cache={k: v for k, v in ctx.cache.items() if k in SPLIT_FREE_CACHE})


@dataclass
class Signature:
    score: float
    supported: bool
    stats: dict = field(default_factory=dict)
    absorbed: dict | None = None
    """Evidence that the fit absorbed the effect into its own parameters, for effects that a
    fit can reproduce in held-out views too (so no held-out shrink can confirm them):
    ``{"supported": bool, "statistic": name, "value": .., "se": .., "bar": .., "reason": ..}``,
    read by the verdict only when no effect closes the held-out gap. None: not measured."""


@dataclass
class Extension:
    prediction: np.ndarray | None
    """``[V, H, W, 3]`` the model's image with the effect; None for ``noise`` (mean unchanged)."""
    params: dict
    noise: NoiseModel | None = None
    """Noise the extension explains beyond the floor (``noise``; a response curve whose slope
    shows in the photos' noise), scored as the expected |noise| it adds."""
    where: np.ndarray | None = None
    """``[V, H, W]`` where the effect lies: for ``noise`` (which leaves the mean alone) the
    expected |extra noise|, for an effect that adds light or moves the image the change
    beyond the extension's own scale refit; None: the diagnosis maps the whole change the
    extension makes to the image (camera effects, whose scale is part of the effect)."""
    absorbed_where: np.ndarray | None = None
    """``[V, H, W]`` where the effect lies when the fit absorbed it (:attr:`Signature.absorbed`):
    the change the model predicts for it (the indirect or near light; a response curve's
    change of the radiance), which the fitted parameters already reproduce, so the
    extension's change of the image does not show it."""


# ---------------------------------------------------------------- helpers

def _irls_l1(A: np.ndarray, y: np.ndarray, iters: int, weighted_solve: Callable) -> np.ndarray:
    """``argmin sum |A x - y|`` by iteratively reweighted least squares: *weighted_solve*
    ``(A, y, w) -> x`` minimises ``sum w (A x - y)^2`` under the caller's constraints."""
    A = np.asarray(A, np.float64)
    y = np.asarray(y, np.float64)
    if len(y) == 0:
        return np.zeros(A.shape[1])
    eps = 1e-4 * max(float(np.abs(y).mean()), 1e-8)
    w = np.ones(len(y))
    x = np.zeros(A.shape[1])
    for _ in range(iters):
        x = weighted_solve(A, y, w)
        w = 1.0 / np.maximum(np.abs(A @ x - y), eps)
    return x


def l1_lstsq(A: np.ndarray, y: np.ndarray, iters: int = 8, nonneg: tuple[int, ...] = ()) -> np.ndarray:
    """Least absolute deviations ``argmin_x sum |A x - y|`` by iteratively reweighted least
    squares: the fits minimise the residual the diagnosis scores (L1), so a few badly
    modelled highlights do not drag a gain. Columns in *nonneg* are clipped at 0: the most
    negative of them is set to 0 and the rest refitted, until none is negative."""

    def solve(A, y, w):
        sw = np.sqrt(w)[:, None]
        free = list(range(A.shape[1]))
        while True:
            x = np.zeros(A.shape[1])
            if free:
                x[free], *_ = np.linalg.lstsq(A[:, free] * sw, y * sw[:, 0], rcond=None)
            negative = [j for j in nonneg if j in free and x[j] < 0]
            if not negative:
                return x
            free.remove(min(negative, key=lambda j: x[j]))

    return _irls_l1(A, y, iters, solve)


def l1_nnls(A: np.ndarray, y: np.ndarray, iters: int = 8) -> np.ndarray:
    """Non-negative least absolute deviations ``argmin_{x >= 0} sum |A x - y|`` by
    iteratively reweighted non-negative least squares (:func:`scipy.optimize.nnls`)."""
    from scipy.optimize import nnls

    def solve(A, y, w):
        # the weighted problem through its Gram matrix: |R x - z| with R^T R = A^T W A
        # and R^T z = A^T W y has the same minimiser and is (columns x columns) small
        Aw = A * w[:, None]
        gram = Aw.T @ A
        try:
            R = np.linalg.cholesky(gram + 1e-12 * max(np.trace(gram), 1e-30) * np.eye(A.shape[1])).T
            return nnls(R, np.linalg.solve(R.T, Aw.T @ y), maxiter=50 * A.shape[1])[0]
        except np.linalg.LinAlgError:  # (near-)collinear layers: the tall problem itself
            sw = np.sqrt(w)
            return nnls(A * sw[:, None], y * sw, maxiter=50 * A.shape[1])[0]

    return _irls_l1(A, y, iters, solve)


def channel_gain(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-channel L1 gain of y ~ g x over ``[N, 3]`` samples."""
    return np.array([l1_lstsq(x[:, c:c + 1], y[:, c])[0] for c in range(x.shape[1])])


def refit_gain(ctx: Context, obj: np.ndarray, coverage=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel gain of an object layer on the training views -> (scaled obj, gain)."""
    tm = ctx.split.train_mask()
    cov = ctx.cov if coverage is None else coverage[..., None]
    target = ctx.buf.photo - (1.0 - cov) * ctx.buf.background
    g = channel_gain(obj[tm], target[tm])
    return obj * g, g


def change_beyond_gain(ctx: Context, prediction: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """``[V, H, W]`` |prediction - the model at the same per-channel gain|, channel mean: what
    an extension changes in the image beyond the scale it refits along with its effect (the
    where-map of an effect that adds light or moves and blurs the image, so that a
    brightness change of the whole object does not outweigh the effect's own)."""
    return np.abs(prediction - ctx.image(ctx.obj * gain)).mean(-1)


def corr(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else 0.0


def l1(ctx: Context, pred: np.ndarray, mask: np.ndarray) -> float:
    return float(np.abs(ctx.buf.photo - pred)[mask].mean())


def _per_view_gains(ctx: Context, per_channel: bool, obj: np.ndarray | None = None) -> np.ndarray:
    """``[V, 3]`` L1 gains of each view's object layer (default: the base one; fit pixels)."""
    t = ctx.target_obj
    obj = ctx.obj if obj is None else obj
    gains = np.ones((ctx.buf.n_views, 3))
    for v in range(ctx.buf.n_views):
        m = ctx.split.fit_pixels(v) & (ctx.buf.coverage[v] > 0)
        x, y = obj[v][m], t[v][m]
        if len(x) < 10:
            continue
        if per_channel:
            gains[v] = channel_gain(x, y)
        else:
            gains[v] = float(l1_lstsq(x.reshape(-1, 1), y.reshape(-1))[0])
    return gains


def _interior(ctx: Context) -> np.ndarray:
    """``[V, H, W]``: fully covered hits at least 2 px inside the hit region (computed once)."""
    from scipy import ndimage

    if "interior" not in ctx.cache:
        ctx.cache["interior"] = (np.stack([ndimage.binary_erosion(m, iterations=2) for m in ctx.buf.hit])
                                 & (ctx.buf.coverage >= 1.0))
    return ctx.cache["interior"]


SPILL_P = 1e-3
"""Light outside the silhouette counts when more views have it than chance allows: one-sided
sign test over the views, p below this."""
SPILL_EDGE_PX = 1.5
"""How far beyond the object's edge the spill ring's pixel centres lie, roughly: the ring is
2 px (city block) beyond the last object pixel, whose centre is about 0.5 px inside the edge."""


def light_outside_silhouette(ctx: Context) -> dict:
    """How much of the object's light the photos have just outside its silhouette, on the
    training views, computed once.

    The ring is the pixels 2 px (city block) beyond both the photo's mask and the model's
    coverage; the first ring is left out, since it still holds pixels the object covers
    partly that the model's 2 x 2 rays missed. In each view the ring's residual against the
    background plate is fitted as ``photo - plate ~ a (photo at the nearest mask pixel -
    plate)`` by least squares. ``fraction`` is the median of a over the views and ``p`` a
    one-sided sign test of a > 0 over the views where a is not exactly 0: a background's
    texture biases a within a view, with a sign that changes between views taken from
    elsewhere, and a defocus blur, which depends on depth, gives a few views most of the
    light (`bowl` 1x: median 0.003, largest 0.058, all 28 views positive). A sharp
    silhouette gives 0 (exactly 0 on a synthetic black background). ``edge_sigma_px`` is the
    Gaussian blur whose edge profile leaves that fraction ``SPILL_EDGE_PX`` beyond the edge
    (0 when not ``significant``); the fraction is relative to the edge pixel, which a blur
    also dims, so it is an upper estimate."""
    from scipy import ndimage
    from scipy.stats import binom, norm

    if "spill" in ctx.cache:
        return ctx.cache["spill"]
    buf = ctx.buf
    per_view = []
    for v in ctx.split.train:
        if not buf.mask[v].any():
            continue
        obj = buf.mask[v] | (buf.coverage[v] > 0)
        ring = ndimage.binary_dilation(obj, iterations=2) & ~ndimage.binary_dilation(obj, iterations=1)
        _, (iy, ix) = ndimage.distance_transform_edt(~buf.mask[v], return_indices=True)
        photo, plate = luminance(buf.photo[v]), luminance(buf.background[v])
        x = (photo[iy, ix] - plate)[ring].astype(np.float64)
        y = (photo - plate)[ring].astype(np.float64)
        sxx = float((x * x).sum())
        if len(x) > 16 and sxx > 0:
            per_view.append(float((x * y).sum() / sxx))
    a_v = np.asarray(per_view)
    nonzero = a_v[a_v != 0]
    positive = int((nonzero > 0).sum())
    p = float(binom.sf(positive - 1, len(nonzero), 0.5)) if len(nonzero) else 1.0
    a = float(np.median(a_v)) if len(a_v) else 0.0
    significant = bool(a > 0 and p < SPILL_P)
    sigma = float(SPILL_EDGE_PX / norm.isf(min(a, 0.49))) if significant else 0.0
    out = {"fraction": a, "p": p, "views_positive": positive, "views": len(per_view), "significant": significant,
           "edge_sigma_px": sigma}
    ctx.cache["spill"] = out
    return out


# ---------------------------------------------------------------- effects

class Effect:
    name: str = ""
    needs: str = ""
    """``pathtraced`` when the extension needs the Mitsuba layers, ``anisotropic`` when it
    needs ``ModelBuffers.anisotropic_change``."""
    nests: str | None = None
    """A simpler effect this one contains (white balance contains exposure)."""

    def signature(self, ctx: Context) -> Signature:
        raise NotImplementedError

    def extend(self, ctx: Context) -> Extension:
        raise NotImplementedError


def _direction_basis(d: np.ndarray, degree: int) -> np.ndarray:
    """``[n, 4]`` (degree 1) or ``[n, 9]`` (degree 2): the real spherical harmonics up to
    *degree* of unit directions ``d [n, 3]``, without their constant factors."""
    x, y, z = d.T
    cols = [np.ones_like(x), x, y, z]
    if degree >= 2:
        cols += [x * y, y * z, x * z, x * x - y * y, 3 * z * z - 1]
    return np.stack(cols, 1)


def _loo_r2(A: np.ndarray, y: np.ndarray) -> float:
    """Leave-one-out R^2 of the least-squares fit ``y ~ A``."""
    n = len(y)
    pred = np.empty(n)
    for k in range(n):
        keep = np.arange(n) != k
        x, *_ = np.linalg.lstsq(A[keep], y[keep], rcond=None)
        pred[k] = A[k] @ x
    ss = float(((y - y.mean()) ** 2).sum())
    return float(1.0 - ((y - pred) ** 2).sum() / ss) if ss > 0 else float("nan")


QUADRATIC_VIEWS = 18
"""Views needed before the viewpoint test also tries degree 2 (9 coefficients): with fewer,
leaving one view out leaves too few per coefficient."""


def view_direction_r2(ctx: Context, per_view: np.ndarray) -> float:
    """How well the direction a view sees the object from predicts a per-view value:
    leave-one-out R^2 of a fit on the mean view direction over the object's pixels, the
    better of a linear one and (with >= ``QUADRATIC_VIEWS`` views) one of degree 2 in the
    direction (NaN with fewer than 8 views). Leave-one-out scores choose between the two as
    cross-validation does; a model with more coefficients only wins where it predicts views
    it was not fitted on.

    Near or below 0 for values drawn per view at random (a camera's exposure), near 1 for a
    smooth function of the viewpoint (an appearance the model gets wrong from some sides,
    such as light through a translucent object). Degree 2 holds looks that are the same from
    opposite sides but differ between above and the side (the inside of a bowl seen from
    above): the shared `bowl` subsurface capture's gains give 0.19 linear, 0.81 quadratic,
    its exposure capture's -0.23 and -0.65 (docs/benchmarks.md)."""
    buf = ctx.buf
    n = buf.n_views
    if n < 8:
        return float("nan")
    if "view_directions" not in ctx.cache:
        d = np.stack([buf.view_dir[v][buf.hit[v]].mean(0) if buf.hit[v].any() else np.zeros(3) for v in range(n)])
        ctx.cache["view_directions"] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    d = ctx.cache["view_directions"]
    y = np.asarray(per_view, np.float64)
    r2 = _loo_r2(_direction_basis(d, 1), y)
    if n >= QUADRATIC_VIEWS:
        r2 = max(r2, _loo_r2(_direction_basis(d, 2), y))
    return r2


def follows_viewpoint(r2: float) -> bool:
    """A :func:`view_direction_r2` above ``Exposure.VIEW_R2``: the viewpoint predicts the values."""
    return bool(np.isfinite(r2) and r2 > Exposure.VIEW_R2)


class Exposure(Effect):
    name = "exposure"
    GAIN_STD_STOPS = 0.05
    """Per-view gains spreading more than 0.05 stops (3.5 %): beyond what a fitted model's
    view-dependent error gives (measured on clean captures, docs/benchmarks.md)."""
    VIEW_R2 = 0.5
    """Per-view gains that the viewpoint predicts this well (leave-one-out R^2, see
    :func:`view_direction_r2`) are the object's view-dependent look, not the camera's
    exposure, which does not depend on where the camera stands. A subsurface capture's gains
    give 0.87, an exposure capture's -0.29 (docs/benchmarks.md). An auto-exposure that
    follows the brightness of the scene behind the object smoothly around the orbit would be
    missed by this rule."""

    @staticmethod
    def gain_spread(ctx: Context, obj: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
        """(per-view log2 gains ``[V]``, their std, :func:`view_direction_r2` of them) of an
        object layer (default: the base one, computed once) against the photos."""
        if obj is None and "gain_spread" in ctx.cache:
            return ctx.cache["gain_spread"]
        stops = np.log2(np.maximum(_per_view_gains(ctx, False, obj)[:, 0], 1e-6))
        out = stops, float(np.std(stops)), view_direction_r2(ctx, stops)
        if obj is None:
            ctx.cache["gain_spread"] = out
        return out

    def signature(self, ctx):
        stops, s, r2 = self.gain_spread(ctx)
        return Signature(s, s > self.GAIN_STD_STOPS and not follows_viewpoint(r2),
                         {"per_view_stops_std": s, "gain_view_direction_r2": r2,
                          "per_view_stops": stops.round(4).tolist()})

    def extend(self, ctx):
        g = _per_view_gains(ctx, per_channel=False)
        return Extension(ctx.image(ctx.obj * g[:, None, None, :1]), {"gain": g[:, 0].round(5).tolist()})


class WhiteBalance(Effect):
    name = "white_balance"
    nests = "exposure"
    CHROMA_STD = 0.03
    """Per-view log chromaticity (log gain of a channel minus the mean log gain) varying by
    more than 3 % between views."""

    def signature(self, ctx):
        """As for exposure, a per-view colour that the viewpoint predicts (mean leave-one-out
        R^2 over the channels above ``Exposure.VIEW_R2``) is the object's look, not the camera's."""
        g = np.log(np.maximum(_per_view_gains(ctx, per_channel=True), 1e-6))
        chroma = g - g.mean(1, keepdims=True)
        s = float(np.std(chroma - chroma.mean(0), axis=0).mean())
        r2 = [view_direction_r2(ctx, chroma[:, c]) for c in range(chroma.shape[1])]
        r2 = float(np.mean(r2)) if all(np.isfinite(r2)) else float("nan")
        return Signature(s, s > self.CHROMA_STD and not follows_viewpoint(r2),
                         {"per_view_chroma_std": s, "chroma_view_direction_r2": r2})

    def extend(self, ctx):
        g = _per_view_gains(ctx, per_channel=True)
        return Extension(ctx.image(ctx.obj * g[:, None, None, :]), {"rgb_gain": g.round(5).tolist()})


CONTRAST_RADIUS = 0.5
"""Radius, as a fraction of the object's rms radius (that of its surface cells about their
centroid: 0.57-0.69 normalised units on the built-in scenes), of the neighbourhood of each
surface cell, within its material, about which :meth:`ToneCurve.baked_contrast` takes the
cell's albedo, irradiance and controls. A response curve changes the albedo's contrast
wherever the irradiance changes, at every scale; an albedo texture can follow the light by
chance at the scale of the object, where there are few independent patches to average over.
Measured on own fits (docs/benchmarks.md, sixteenth session), beta +- se with the material
means (no radius) and with this one (``scripts/albedo_contrast_probe.py``): clean `statue`
-0.29 +- 0.09 and -0.05 +- 0.17 (its true albedo, a soft checker, reads -0.235 +- 0.056 and
-0.16 +- 0.08 against the model's light), `knot` tone curve 0.5x -0.127 +- 0.022 and
-0.102 +- 0.020, clean `knot` -0.011 and -0.024 (+- 0.018 with the radius), clean `bowl`
-0.04 +- 0.31 and +0.28 +- 0.52."""
TONE_CONTRAST_BAR = 0.03
"""An absorbed compressive response is supported where the albedo's contrast falls with the
irradiance faster than this (beta < -0.03) by :data:`BAKED_SIGNIFICANCE` standard errors.
One-sided: an expansive curve (beta > 0) is left to the residual's own tests (the clean
`bowl` fit's +0.28 +- 0.52 is its fitted light's error, not a curve)."""


class ToneCurve(Effect):
    name = "tone_curve"
    KNOTS = 8
    NONLINEAR_GAIN = 0.03
    """A monotone curve must leave 3 % less training L1 residual than a plain gain."""
    NOISE_BRIGHT_SLOPE = 0.5
    NOISE_SLOPE_DROP = 0.5
    """... or the photos' noise must show the curve's slope: the log-log slope of the noise
    variance against intensity (:meth:`NoiseProfile.log_slopes`) below ``NOISE_BRIGHT_SLOPE``
    over the brighter half of the pixels, and lower by ``NOISE_SLOPE_DROP`` than over the
    darker half. A shot-limited sensor's noise, and Monte Carlo noise, grows about linearly
    or faster at the bright end; a read-noise-limited one is flat throughout (no drop).
    Measured (docs/benchmarks.md): clean, noise, interreflection, near-light and own-fit
    subsurface captures 0.99-1.7 at the bright end; shared-fit subsurface captures 0.39-0.69,
    but rising from the dark end (0.23-0.35); tone-curve captures at 1x -0.53 to -0.02, 1.0-2.0
    lower than at the dark end (at 0.5x, own fit: 0.73, 0.64 lower, not detected). A
    compressive curve flattens the noise where it bends."""

    @classmethod
    def noise_shaped(cls, ctx) -> tuple[bool, tuple[float, float] | None]:
        """Whether the measured noise shows a compressive response, and its (dark, bright)
        log-log slopes (None where the noise is not measurable)."""
        prof = measured_noise(ctx).profile
        slopes = prof.log_slopes() if prof is not None else None
        shaped = slopes is not None and slopes[1] < cls.NOISE_BRIGHT_SLOPE and slopes[0] - slopes[1] > cls.NOISE_SLOPE_DROP
        return bool(shaped), slopes

    @staticmethod
    def baked_contrast(ctx) -> dict:
        """How the fitted albedo's contrast changes with the model's irradiance, within materials.

        A response curve f acts on each surface point alike in every view, so under one
        lighting a fit absorbs it into the albedo, rho' = f(rho E) / E. The albedo's level
        then follows E, but so would an error of the fitted light (and a fit may take a power
        of E into its light); what neither can make is a contrast that depends on E. The log
        ratio of two materials, or of two channels of one, at the same irradiance is
        log f(rho_1 E) - log f(rho_2 E) ~ g(rho E) (log rho_1 - log rho_2), g = d log f / d log x
        the curve's local log-log slope: a compressive curve (g falling with x) flattens the
        albedo's contrast where the light is bright, an expansive one steepens it, and a
        light's error, which multiplies every material and channel alike, leaves it.

        Over surface cells within each material (:class:`MaterialCells`), per channel c, the
        cell's log albedo about the object's mean, y_c, is regressed on
        beta ybar_c (L - L_m): ybar_c its material's mean of y_c, L the cell's log irradiance
        log E_env (luminance of the diffuse radiance over the albedo's) and L_m its mean over
        the cells of the same material within :data:`CONTRAST_RADIUS` (y, L and the controls
        are all taken about that local mean, so that what a texture shares with the light at
        the object's scale is left out). Held fixed, each with its own coefficient per
        channel: L, the normal's degree-2
        spherical harmonics (what a distant light's error leaves, as in
        :meth:`NearLight.baked`), the cavity A = 1 - AO, and rho_c A and its square, rho_c the
        material's mean albedo: interreflection bakes log(1 + k rho_c A) into the albedo, which
        raises a bright material in the cavities more than a dark one, and so also steepens the
        contrast where E is low. beta is then
        d log(contrast) / d log E: 0 for a linear camera, about -s x / (1 + s x) for
        f(x) = (1 + s) x / (1 + s x) at x. Standard errors by jackknife over the blocks of
        :data:`BAKED_BLOCK`; ``correlation`` is the partial correlation of the regression;
        ``level`` the median diffuse radiance of the cells' pixels (all channels), the level
        beta was measured at."""
        if "tone_contrast" not in ctx.cache:
            ctx.cache["tone_contrast"] = ToneCurve._baked_contrast(ctx)
        return ctx.cache["tone_contrast"]

    @staticmethod
    def _baked_contrast(ctx) -> dict:
        b = ctx.buf
        alb_l = luminance(b.albedo)
        e_env = luminance(b.diffuse) / np.maximum(alb_l, 1e-3)
        m = ctx.split.train_mask() & _interior(ctx) & b.hit & (alb_l > 0.02) & (e_env > 1e-3)
        out = {"beta": 0.0, "beta_se": None, "correlation": 0.0, "correlation_se": None, "cells": 0}  # not measurable
        if m.sum() < 100:
            return out
        alb = b.albedo[m]
        cells = MaterialCells.of(b.p_norm[m], alb)
        n = len(cells.count)
        if n < 30:
            return out
        centres = cells.mean(b.p_norm[m])
        radius = CONTRAST_RADIUS * float(np.sqrt(((centres - centres.mean(0)) ** 2).sum(1).mean()))

        def local(values):
            return cells.locally_demeaned(values, centres, radius)

        y = cells.mean(np.log(np.maximum(alb, 1e-3)))  # [n, 3]
        y = y - y.mean(0)
        y_mat = cells.material_means(y)
        albedo_mat = cells.material_means(cells.mean(alb))
        log_e = local(cells.mean(np.log(np.maximum(e_env[m], 1e-3))))
        cavity = local(cells.mean(1.0 - b.ambient_occlusion[m]))
        sh = local(cells.mean(_direction_basis(b.normal[m].reshape(-1, 3), 2)[:, 1:]))
        per_channel = np.concatenate([log_e[:, None], cavity[:, None], sh], 1)  # [n, k]
        # rows (channel, cell): the interaction, the response, the controls (block-diagonal per channel)
        x_all = (y_mat * log_e[:, None]).T.reshape(-1)
        y_all = local(y).T.reshape(-1)
        width = per_channel.shape[1] + 2  # controls per channel
        controls = np.zeros((3 * n, 3 * width))
        for c in range(3):
            interreflection = albedo_mat[:, c] * cavity  # log(1 + k rho A) to second order
            rows, first = slice(c * n, (c + 1) * n), c * width
            controls[rows, first:first + width - 2] = per_channel
            controls[rows, first + width - 2] = interreflection
            controls[rows, first + width - 1] = interreflection ** 2
        block = np.tile(cells.block, 3)
        n_blocks = int(block.max()) + 1
        design = np.concatenate([x_all[:, None], y_all[:, None], controls], 1)
        gram = np.stack([design[block == i].T @ design[block == i] for i in range(n_blocks)])  # per block
        total = gram.sum(0)
        whole = _partial_slope(total)
        if whole is not None:
            jack = np.asarray([j for j in (_partial_slope(total - g) for g in gram) if j is not None]).reshape(-1, 2)
            out = {"beta": whole[0], "beta_se": jackknife_se(jack[:, 0]), "correlation": whole[1],
                   "correlation_se": jackknife_se(jack[:, 1]), "cells": n, "blocks": n_blocks,
                   "level": float(np.median(b.diffuse[m]))}
        return out

    @staticmethod
    def contrast_falls(baked: dict) -> bool:
        """Whether :meth:`baked_contrast`'s beta is below -:data:`TONE_CONTRAST_BAR` by
        :data:`BAKED_SIGNIFICANCE` standard errors (a compressive curve the fit absorbed)."""
        se = baked["beta_se"]
        return bool(se is not None and -baked["beta"] > TONE_CONTRAST_BAR + BAKED_SIGNIFICANCE * se)

    @staticmethod
    def absorbed_strength(baked: dict) -> float | None:
        """The s of the response (1 + s) x / (1 + s x) whose contrast slope is *baked*'s beta
        at its radiance level y (f maps [0, 1] onto itself): at y = f(x), beta = -s x / (1 + s x)
        = -s y / (1 + s), so s / (1 + s) = -beta / y (capped at 0.9). None where beta is not
        negative."""
        if baked["beta"] >= 0 or not baked.get("level"):
            return None
        q = min(-baked["beta"] / baked["level"], 0.9)
        return float(q / (1.0 - q))

    def _fit(self, ctx):
        """Monotone piecewise-linear response in log radiance, log y = a + sum_j s_j seg_j(log x)
        with segment slopes s_j >= 0 (non-negative least squares); knots at quantiles of the
        training radiance, the end segments extended linearly."""
        from scipy.optimize import nnls

        if "tone" in ctx.cache:
            return ctx.cache["tone"]
        m = ctx.split.train_mask() & _interior(ctx)
        lx = np.log(np.maximum(ctx.buf.radiance[m], 1e-4)).reshape(-1)
        ly = np.log(np.maximum(ctx.buf.photo[m], 1e-4)).reshape(-1)
        knots = np.quantile(lx, np.linspace(0, 1, self.KNOTS + 1))

        def basis(l):
            cols = [np.minimum(l, knots[1]) - knots[0]]
            cols += [np.clip(l - knots[j], 0.0, knots[j + 1] - knots[j]) for j in range(1, self.KNOTS - 1)]
            cols += [np.maximum(l - knots[self.KNOTS - 1], 0.0)]
            return np.stack(cols, -1)

        sub = np.random.default_rng(0).choice(len(lx), min(len(lx), 60000), replace=False)
        Bm = basis(lx[sub])
        A = np.concatenate([np.ones((len(sub), 1)), -np.ones((len(sub), 1)), Bm], 1)
        coef, _ = nnls(A, ly[sub], maxiter=5000)
        a, slopes = coef[0] - coef[1], coef[2:]

        def curve(v):
            return np.exp(a + basis(np.log(np.maximum(v, 1e-4))) @ slopes)

        ctx.cache["tone"] = (curve, knots, slopes, a)
        return ctx.cache["tone"]

    def _beyond_gain(self, ctx) -> tuple[float, float]:
        """(how much less training L1 residual the curve leaves than one grey gain, as a
        fraction of the gain's; that gain), on the interior training pixels."""
        if "tone_beyond_gain" not in ctx.cache:
            curve, *_ = self._fit(ctx)
            m = ctx.split.train_mask() & _interior(ctx)
            x, y = ctx.buf.radiance[m], ctx.buf.photo[m]
            g = float(channel_gain(x.reshape(-1, 1)[::7], y.reshape(-1)[::7, None])[0])
            e_gain = np.abs(y - g * x).mean()
            e_curve = np.abs(y - curve(x)).mean()
            ctx.cache["tone_beyond_gain"] = (float(1.0 - e_curve / max(e_gain, 1e-12)), g)
        return ctx.cache["tone_beyond_gain"]

    def signature(self, ctx):
        m = ctx.split.train_mask() & _interior(ctx)
        s, _ = self._beyond_gain(ctx)
        # A response curve f acts on each surface point alike in every view, so on diffuse
        # parts a fit absorbs it into the albedo, rho' = f(rho E) / E, leaving no residual but
        # an albedo that falls (compressive f) or rises with the irradiance E. Reported, not
        # scored: an albedo can also correlate with the light by design.
        alb = luminance(ctx.buf.albedo)
        ok = m & (alb > 1e-3)
        irr = luminance(ctx.buf.diffuse) / np.maximum(alb, 1e-3)
        c_baked = corr(np.log(alb[ok]), np.log(np.maximum(irr[ok], 1e-4))) if ok.sum() > 16 else 0.0
        # A camera's response is the same in every view. When the views still need gains of
        # their own once the curve is applied, and the viewpoint predicts those gains, the
        # curve stands in for a look of the object that changes with the side it is seen
        # from (light through a translucent object flattens its shading from the lit side):
        # subsurface captures keep 0.12-0.16 stops (R^2 0.73-0.87), tone-curve captures
        # 0.012-0.015 (docs/benchmarks.md).
        _, spread, r2 = Exposure.gain_spread(ctx, ctx.cov * self._curved(ctx))
        view_dependent = spread > Exposure.GAIN_STD_STOPS and follows_viewpoint(r2)
        # What a fit cannot absorb is the noise: a response curve shapes the sensor's noise by
        # its slope f', amplified in the darks and compressed in the highlights, so at the bright
        # end the noise no longer grows with the intensity as a linear sensor's (or Monte
        # Carlo) noise does.
        noise_shaped, slopes = self.noise_shaped(ctx)
        # What a fit leaves of the curve's mean: an albedo whose contrast between materials
        # and channels falls where the light is bright (baked_contrast)
        baked = self.baked_contrast(ctx)
        se = baked["beta_se"]
        absorbed = {"supported": self.contrast_falls(baked) and not view_dependent,
                    "statistic": "albedo_contrast_follows_irradiance", "value": -baked["beta"], "se": se,
                    "bar": TONE_CONTRAST_BAR,
                    "reason": (f"absorbed by the fit: no effect closes the held-out gap, but within each material "
                               f"the fitted albedo's contrast, between materials and between channels, falls "
                               f"where the model's irradiance is high: d log(contrast) / d log E = "
                               f"{baked['beta']:.3f} +- {se or 0.0:.3f} (0 for a linear camera; an error of "
                               f"the light scales every material and channel alike): the fit took a "
                               f"compressive camera response for surface colour")}
        return Signature(s, (s > self.NONLINEAR_GAIN or noise_shaped) and not view_dependent,
                         {"explained_beyond_gain": s, "albedo_correlation_with_irradiance": c_baked,
                          "per_view_stops_std_after_curve": spread, "gain_after_curve_view_direction_r2": r2,
                          "noise_log_slopes_dark_bright": slopes, "noise_shaped_by_response": noise_shaped,
                          "albedo_contrast_follows_irradiance": baked}, absorbed=absorbed)

    def _curved(self, ctx):
        """``[V, H, W, 3]`` the model's radiance through the fitted curve (computed once)."""
        if "tone_radiance" not in ctx.cache:
            ctx.cache["tone_radiance"] = self._fit(ctx)[0](ctx.buf.radiance)
        return ctx.cache["tone_radiance"]

    def extend(self, ctx):
        """The curve on the model's radiance; where the photos' noise shows the curve's slope
        (:meth:`noise_shaped`), the curve also explains that noise: photo = f(x + n), whose
        noise f'(x) n is the measured one, beyond the floor as for ``noise``. A fit to the
        curved photos has absorbed the mean, f(rho E) = rho' E, but not the noise; where the
        curve leaves the training pixels no less residual than one grey gain, the mean is
        that gain (``curve_applied`` false), so that a curve fitted to nothing left does not
        add its own error to the noise it explains."""
        _, knots, w, a = self._fit(ctx)
        shaped, _ = self.noise_shaped(ctx)
        beyond, g = self._beyond_gain(ctx)
        # fitted on the training pixels: a curve that leaves them no less residual than one
        # gain (the fit absorbed the curve's mean) is that gain, and the noise is what is left
        curved = self._curved(ctx) if beyond > 0 else g * ctx.buf.radiance
        # where a curve the fit absorbed lies: |f(x) - x| at the model's radiance r = f(x),
        # f the curve whose contrast slope the albedo shows (absorbed_strength)
        baked = self.baked_contrast(ctx)
        s_absorbed = self.absorbed_strength(baked) if self.contrast_falls(baked) else None
        absorbed_where = None
        if s_absorbed is not None:
            r = np.clip(ctx.cov * ctx.buf.radiance, 0.0, 1.0)
            absorbed_where = luminance(r - r / (1.0 + s_absorbed - s_absorbed * r))
        return Extension(ctx.image(ctx.cov * curved),
                         {"log_knots": knots.round(4).tolist(), "log_slopes": w.round(4).tolist(), "log_offset": float(a),
                          "model": "log y = a + sum_j s_j seg_j(log x), s_j >= 0",
                          "curve_applied": bool(beyond > 0), "gain_instead": None if beyond > 0 else g,
                          "explains_noise": shaped, "absorbed_curve_s": s_absorbed},
                         noise=measured_noise(ctx) if shaped else None, absorbed_where=absorbed_where)


RELATIVE_R2_SPREAD = 0.01
"""The views must image a surface point at squared radii (1 at the corners) that differ by
this much (rms about the point's mean) for :meth:`Vignetting.relative_falloff` to measure
anything."""


class Vignetting(Effect):
    name = "vignetting"
    FALLOFF = 0.03
    """The fitted radial gain must fall by more than 3 % across the object's radial range."""
    RELATIVE_T = 2.0
    """... and, where the rig images the same surface points at different radii, those points
    must darken where they are imaged further out (:meth:`relative_falloff`), at a t below
    -2. Measured (docs/benchmarks.md): own-fit `knot` vignetting 0.5x t = -30 and -37.6 (two
    fits), shared `statue` 1x -28, shared `bowl` 1x -2.3 and -4.0 (two clean fits), shared
    `bowl` 0.5x -0.31, which the gate loses (the clean `bowl` fits' bias, t = +4.4 to +5.8,
    takes it towards 0); clean captures +5.6 to +6.2 (`knot`), -0.6 (own-fit `statue`, whose
    image-space fall-off, 11.7 %, is its silhouette's error: the gate's reason)."""

    def _fit(self, ctx):
        if "vig" in ctx.cache:
            return ctx.cache["vig"]
        h, w = ctx.buf.photo.shape[1:3]
        r2 = np.broadcast_to(image_radius(h, w) ** 2, ctx.buf.coverage.shape)
        m = ctx.split.train_mask() & (ctx.buf.coverage > 0)
        x = ctx.obj[m]
        y = ctx.target_obj[m]
        rr = r2[m][:, None]
        # y = x (g_c + a r^2 + b r^4): linear in (g_c, a, b)
        cols = [np.where(np.arange(3)[None, :] == c, x, 0.0).reshape(-1) for c in range(3)]
        cols += [(x * rr).reshape(-1), (x * rr * rr).reshape(-1)]
        A = np.stack(cols, -1)
        sub = np.random.default_rng(0).choice(len(A), min(len(A), 200000), replace=False)
        coef = l1_lstsq(A[sub], y.reshape(-1)[sub])
        g, a, b = coef[:3], coef[3] / coef[:3].mean(), coef[4] / coef[:3].mean()
        rmax = float(np.sqrt(r2[m].max())) if m.any() else 1.0
        ctx.cache["vig"] = (g, a, b, r2, rmax)
        return ctx.cache["vig"]

    def relative_falloff(self, ctx) -> dict:
        """The radial falloff measured within each surface point, across the views that see it.

        A lens darkens a surface point when the point is imaged far from the centre, whatever
        the point; the model's own errors (and whatever part of a vignetting the fit baked into
        its albedo) belong to the surface point. So the log-ratio photo / model of each training
        pixel, and its r^2, are taken relative to their means over the pixels that see the same
        surface cell (32^3 voxels of the normalised frame) and over the view, and the slope of
        one on the other is fitted by least squares with n.v and (n.v)^2 (likewise centred:
        grazing views of a point lie towards the outline) as controls. Its standard error is
        cluster-robust over 8 x 8 pixel tiles of each view. A clean capture's radial trend
        comes from where its model errors sit on the object, and has no such slope."""
        if "vig_rel" not in ctx.cache:
            ctx.cache["vig_rel"] = self._relative_slope(ctx)
        return ctx.cache["vig_rel"]

    @staticmethod
    def _relative_slope(ctx) -> dict:
        buf = ctx.buf
        v, h, w = buf.hit.shape
        m = ctx.split.train_mask() & _interior(ctx)
        x = luminance(ctx.obj)[m]
        y = luminance(ctx.target_obj)[m]
        ok = (x > 1e-3) & (y > 1e-3)
        none = {"slope_r2": 0.0, "t": 0.0, "pixels": 0}
        if ok.sum() < 1000:
            return none

        def at_pixels(a):  # a per-view / per-row / per-column array at the pixels used
            return np.broadcast_to(a, m.shape)[m][ok]

        r2 = at_pixels(image_radius(h, w) ** 2)
        ndv = np.abs((buf.normal * buf.view_dir).sum(-1))[m][ok]
        lr = np.log(y[ok] / x[ok])
        ijk = np.clip(((buf.p_norm[m][ok] + 1.0) * 16).astype(np.int64), 0, 31)
        cell = (ijk[:, 0] * 32 + ijk[:, 1]) * 32 + ijk[:, 2]
        view = at_pixels(np.arange(v)[:, None, None])
        tile = (view * ((h + 7) // 8) + at_pixels(np.arange(h)[None, :, None] // 8)) * ((w + 7) // 8) \
            + at_pixels(np.arange(w)[None, None, :] // 8)
        seen_views = np.zeros(32 ** 3, np.int64)  # views that see each cell
        np.add.at(seen_views, np.unique(cell * v + view) // v, 1)
        keep = seen_views[cell] >= 2
        _, cell_k = np.unique(cell[keep], return_inverse=True)
        _, view_k = np.unique(view[keep], return_inverse=True)

        def centred(a):
            for gid in (cell_k, view_k):
                n = np.bincount(gid).astype(np.float64)
                a = a - (np.bincount(gid, a) / np.maximum(n, 1))[gid]
            return a

        # alternate the two centrings towards the two-way fixed effects (a few sweeps converge)
        cs = [c[keep] for c in (lr, r2, ndv, ndv * ndv)]
        for _ in range(4):
            cs = [centred(c) for c in cs]
        # a control that no view changes for the same point (a fixed rig) drops out; without
        # any spread of r^2 within the points there is nothing to measure
        spread = [float(np.sqrt(np.mean(c * c))) for c in cs[1:]]
        if spread[0] < 1e-4 or len(cs[0]) < 1000:
            return none
        # ... nor where the views image each point at about the same radius (a rig that keeps
        # the object in one place): r^2 then varies only across a cell's own pixels, which are
        # other surface points, and the slope is the surface's, not the lens's
        cv = cell[keep] * v + view[keep]
        _, cv_k = np.unique(cv, return_inverse=True)
        cv_r2 = np.bincount(cv_k, r2[keep]) / np.bincount(cv_k)
        cv_cell = np.zeros(len(cv_r2), np.int64)
        cv_cell[cv_k] = cell_k
        across_views = cv_r2 - (np.bincount(cv_cell, cv_r2) / np.bincount(cv_cell))[cv_cell]
        if float(np.sqrt(np.mean(across_views**2))) < RELATIVE_R2_SPREAD:
            return none
        yy = cs[0]
        X = np.stack([c for c, sd in zip(cs[1:], spread) if sd >= 1e-4], -1)
        inv = np.linalg.inv(X.T @ X)
        beta = inv @ (X.T @ yy)
        u = yy - X @ beta
        _, tile_k = np.unique(tile[keep], return_inverse=True)
        score = np.stack([np.bincount(tile_k, X[:, j] * u) for j in range(X.shape[1])], -1)
        se = float(np.sqrt(max((inv @ (score.T @ score) @ inv)[0, 0], 1e-30)))
        return {"slope_r2": float(beta[0]), "t": float(beta[0] / se), "pixels": int(keep.sum())}

    def signature(self, ctx):
        g, a, b, r2, rmax = self._fit(ctx)
        fall = float(abs(a * rmax**2 + b * rmax**4))
        # the surface-relative slope: does the same surface point darken where it is imaged
        # further out? A gate at t < -2 only (not measurable, as on a rig that images the
        # object at one place, it gates nothing): the clean captures' slopes are biased
        # upwards, +0.08 on `knot`, +0.81 on `bowl`, which took the shared `bowl` vignetting
        # 1x case's slope to t = -2.3 (docs/benchmarks.md, round of 2026-12-16)
        rel = self.relative_falloff(ctx)
        rel_fall = float(-rel["slope_r2"] * rmax**2)
        on_surface = rel["pixels"] == 0 or rel["t"] < -self.RELATIVE_T
        return Signature(fall, fall > self.FALLOFF and on_surface,
                         {"a_r2": float(a), "b_r4": float(b), "falloff_at_object_edge": fall,
                                           "relative_slope_r2": rel["slope_r2"], "relative_slope_t": rel["t"],
                                           "relative_falloff_at_object_edge": rel_fall,
                                           "relative_pixels": rel["pixels"]})

    def extend(self, ctx):
        g, a, b, r2, _ = self._fit(ctx)
        gain = (1.0 + a * r2 + b * r2 * r2)[..., None] * g
        return Extension(ctx.image(ctx.obj * gain), {"rgb_gain": g.round(5).tolist(), "a_r2": float(a), "b_r4": float(b),
                                                     "model": "(1 + a r^2 + b r^4), r = 1 at the corners"})


class Noise(Effect):
    name = "noise"
    RATIO = 1.25
    """Noise std 25 % above the nominal capture's at the median intensity (the model error
    left in the pixel-scale residual of clean 64-spp captures gives 1.11-1.17)."""
    ISOTROPIC_SHARE = 0.2
    """Or, with the std above the nominal capture's at all (ratio > 1), a share above 0.2 of
    the pixel-scale noise variance the same in every colour direction (:func:`colour_split`).
    The 25 % margin is for the model's error and the renderer's Monte Carlo noise, which lie
    along the pixel's colour: the 68 stored diagnoses of clean captures and other effects
    measure 0.015-0.11, those of extra sensor noise 0.28-0.56 (docs/benchmarks.md, tenth
    session of 2026-12-18). A camera's own noise measures about 1, so on photos the nominal
    capture still decides what counts as extra."""

    def signature(self, ctx):
        nm = measured_noise(ctx)
        x, ratio = std_ratio_to_nominal(ctx, nm)
        split = colour_split(ctx)
        isotropic = split.isotropic_share if split is not None else 0.0
        supported = nm.shot > 0 and (ratio > self.RATIO or (ratio > 1.0 and isotropic > self.ISOTROPIC_SHARE))
        return Signature(ratio, supported,
                         {"std_ratio_to_nominal": ratio, "read_variance": nm.read, "shot_variance_per_unit": nm.shot,
                          "median_intensity": x, "isotropic_share": isotropic})

    def extend(self, ctx):
        nm = measured_noise(ctx)
        extra = extra_noise(ctx, nm)
        share = floor_share_along_colour(ctx, extra)
        return Extension(None, {"read_variance": nm.read, "shot_variance_per_unit": nm.shot,
                                "model": "var = read + shot x",
                                "extra_read_variance": extra.read, "extra_shot_variance_per_unit": extra.shot,
                                "extra_model": "var beyond the floor = extra_read + extra_shot x",
                                "floor_share_along_colour": share},
                         noise=nm, where=self.expected_extra_noise(ctx, extra, share))

    @staticmethod
    def expected_extra_noise(ctx, extra: NoiseModel, share: float | None = None) -> np.ndarray:
        """``[V, H, W]`` E[|n|] per pixel (mean over channels) of the noise beyond the floor,
        given the residual: each pixel's residual less its neighbourhood's (a Gaussian of 2 px:
        the model's error is smooth at that scale, white noise is not) is n + f, with n the extra
        noise and f the floor's, both Gaussian 3-vectors over the channels. n has variance
        ``extra.variance(x)`` (:func:`extra_noise`) in each channel, independently, as a
        sensor's photosites do. f has the floor's variance summed over the channels, split
        between the direction of the pixel's colour (the model's radiance) and the two
        directions orthogonal to it by *share* (:func:`floor_share_along_colour`, measured on
        the training residual, when None): Monte Carlo noise of an RGB path tracer is nearly
        all along the colour (every channel follows the same paths), a camera's noise is not.
        The posterior
        of n is Gaussian (mean G r, covariance C_n - G C_n, G = C_n (C_n + C_f)^-1) and E|n| its
        folded mean per channel. Where the noise is, in a map: the pixels whose residual is
        large in the directions the floor does not fill, at intensities where the extra noise
        is strong, rather than every large residual."""
        from scipy import ndimage
        from scipy.special import erf

        r = ctx.residual
        # the model's error is smooth at this scale; the Gaussian keeps 1 / (4 pi 2^2) = 2 %
        # of the pixel's own noise
        r_white = r - np.stack([ndimage.gaussian_filter(r[..., c], (0, 2.0, 2.0)) for c in range(3)], -1)
        x = np.maximum(ctx.base, 0.0)
        share = floor_share_along_colour(ctx, extra) if share is None else share
        eye = np.eye(3)
        out = np.zeros(x.shape[:3])
        for v in range(len(x)):  # per view: [H, W, 3, 3] matrices
            var_f = np.maximum(floor_variance(ctx, x[v]), 1e-12).sum(-1)  # [H, W] over the channels
            colour = _colour_direction(x[v])
            along = colour[..., :, None] * colour[..., None, :]
            cov_f = var_f[..., None, None] * (share * along + (1.0 - share) * (eye - along) / 2.0)
            cov_n = extra.variance(x[v])[..., :, None] * eye
            gain = cov_n @ np.linalg.inv(cov_n + cov_f)
            mu = (gain @ r_white[v][..., :, None])[..., 0]
            sd = np.sqrt(np.maximum(np.diagonal(cov_n - gain @ cov_n, axis1=-2, axis2=-1), 0.0)) + 1e-12
            folded = sd * np.sqrt(2 / np.pi) * np.exp(-0.5 * (mu / sd) ** 2) + mu * erf(mu / (sd * np.sqrt(2)))
            out[v] = folded.mean(-1)
        return np.where(ctx.buf.coverage > 0, out, 0.0)


def std_ratio_to_nominal(ctx: Context, nm: NoiseModel) -> tuple[float, float]:
    """(the median object intensity x, the std of the measured noise *nm* at x over the
    nominal capture's)."""
    x = float(np.median(ctx.base[ctx.buf.hit]))
    nominal = nominal_variance(ctx, np.array([x]))[0]
    return x, float(np.sqrt(nm.variance(np.array([x]))[0] / max(nominal, 1e-12)))


def _colour_direction(x: np.ndarray) -> np.ndarray:
    """``[..., 3]`` unit RGB direction of linear radiance *x* (grey where *x* is black)."""
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.where(norm > 1e-6, x / np.maximum(norm, 1e-6), 1.0 / np.sqrt(3.0))


FLOOR_SHARE_RANGE = (1.0 / 3.0, 0.99)
"""Bounds of :func:`floor_share_along_colour`: 1/3 is a floor the same in every direction;
the upper bound keeps the floor's covariance invertible (clean 64-spp `knot` and `bowl`
captures measure 0.989 and 0.978, docs/benchmarks.md, ninth session of 2026-12-18)."""


@dataclass
class ColourSplit:
    """The pixel-scale noise of the training residual split by direction in RGB (robust
    variances of Immerkaer's high-pass of each channel, medians of squares over chi-square
    medians): along each pixel's colour (the model's radiance direction) and per direction
    orthogonal to it. An RGB path tracer's Monte Carlo noise, and most of the model's error
    at the pixel scale, scale all three channels together and lie along the colour; a
    sensor's noise, independent per photosite, is the same in every direction."""

    var_along: float
    var_orthogonal: float
    """Per dimension of the plane orthogonal to the colour."""
    intensity: np.ndarray | None = None
    """``[bins]`` median linear radiance (mean over the channels) of each intensity bin's
    pixels (12 bins of equal count)."""
    orthogonal_by_intensity: np.ndarray | None = None
    """``[bins]`` ``var_orthogonal`` in each bin: noise the same in every direction grows with
    the intensity as a sensor's does (:func:`extra_noise` reads it)."""

    @property
    def isotropic_share(self) -> float:
        """Share of the total variance ``var_along + 2 var_orthogonal`` that noise the same in
        every direction accounts for (3 ``var_orthogonal``, at most the total): about 0 for a
        floor along the colour, 1 for a camera's noise."""
        total = self.var_along + 2.0 * self.var_orthogonal
        return float(min(3.0 * self.var_orthogonal / total, 1.0)) if total > 0 else 0.0


def _interior_noise_pixels(ctx: Context) -> np.ndarray:
    """``[V, H, W]`` :func:`_noise_pixels` eroded by 2 px, as :func:`fit_noise` measures."""
    from scipy import ndimage

    return np.stack([ndimage.binary_erosion(m, iterations=2) for m in _noise_pixels(ctx)])


def colour_split(ctx: Context) -> ColourSplit | None:
    """:class:`ColourSplit` of the training residual on the noise pixels (as :func:`fit_noise`,
    eroded by 2 px); None where under 100 pixels."""
    if "colour_split" not in ctx.cache:
        from .where import immerkaer_highpass

        valid = _interior_noise_pixels(ctx)
        split = None
        if valid.sum() >= 100:
            hp = immerkaer_highpass(ctx.residual)[valid]
            x = np.maximum(ctx.base[valid], 0.0)
            colour = _colour_direction(x)
            along = (hp * colour).sum(-1)
            orth = ((hp - along[:, None] * colour) ** 2).sum(-1) / (2.0 * np.log(2.0))  # chi-square(2) median, per dim
            level = x.mean(-1)
            edges = np.quantile(level, np.linspace(0.0, 1.0, 13))
            bin_of = np.clip(np.searchsorted(edges, level, side="right") - 1, 0, 11)
            filled = [b for b in range(12) if (bin_of == b).any()]
            split = ColourSplit(float(np.median(along**2)) / 0.4549,  # chi-square(1) median
                                float(np.median(orth)),
                                np.array([np.median(level[bin_of == b]) for b in filled]),
                                np.array([np.median(orth[bin_of == b]) for b in filled]))
        ctx.cache["colour_split"] = split
    return ctx.cache["colour_split"]


def floor_share_along_colour(ctx: Context, extra: NoiseModel) -> float:
    """The share of the floor's pixel-scale variance along each pixel's colour, measured on
    the training residual (:func:`colour_split`), less the extra noise's variance (the same
    in every direction) at the median of the pixels. Within :data:`FLOOR_SHARE_RANGE`; 1/3
    where too few pixels."""
    split = colour_split(ctx)
    if split is None:
        return FLOOR_SHARE_RANGE[0]
    var_n = float(np.median(extra.variance(np.maximum(ctx.base[_interior_noise_pixels(ctx)], 0.0)).mean(-1)))
    f_along, f_orth = max(split.var_along - var_n, 0.0), max(split.var_orthogonal - var_n, 0.0)
    if f_along + 2.0 * f_orth <= 0.0:
        return FLOOR_SHARE_RANGE[0]
    return float(np.clip(f_along / (f_along + 2.0 * f_orth), *FLOOR_SHARE_RANGE))


def extra_noise(ctx: Context, nm: NoiseModel) -> NoiseModel:
    """The noise beyond the floor as a sensor's, ``var = read + shot x`` with both >= 0: fitted
    per intensity bin of the measurement (``nm.profile``), each bin weighted by 1 / the
    floor's variance (relative errors: the bright bins' variances are the largest but no
    better known), to the larger of two estimates of the extra variance per channel:

    * the measured white-noise variance less the floor's, which is capped at the nominal
      capture's and so counts as floor any noise up to that cap, even where the scene's own
      floor is lower;
    * when the measured noise exceeds the nominal capture's at the median intensity (as the
      ``noise`` signature asks): the variance per direction orthogonal to the pixel's colour
      (:func:`colour_split`) less what a floor along the colour leaves there (the nominal
      capture is a path tracer's, whose noise lies :data:`FLOOR_SHARE_RANGE` ``[1]`` along
      the colour). A sensor's noise fills that direction as much as any other. Below the
      nominal, a camera's noise is the floor, whatever its direction.

    On the stored noise captures (true extra shot variance 0.002 x and 0.004 x) the first
    alone gave 0.00025-0.0028 x, the larger of the two 0.0015-0.0040 x (docs/benchmarks.md,
    tenth session of 2026-12-18).

    The difference of the two fitted curves, ``nm.variance(x) - floor(x)``, is not a sensor's:
    the floor is capped at the nominal capture's variance, whose quadratic term makes the
    difference rise and then fall with x, and where the extra noise is weak the difference is
    positive only in a window of mid-tones, so a map from it marked those instead of the
    brightest pixels, where the extra shot noise is largest (docs/benchmarks.md, the ninth
    session of 2026-12-18). Without a profile, or where no bin rises above the floor: the
    measured noise's own shape, scaled to that difference at the median intensity (to 10^-3
    of it where the difference is 0 too: the map's ranking is then the measured noise's)."""
    from scipy.optimize import nnls

    prof = nm.profile
    if prof is not None:
        ok = (prof.weight > 0) & np.isfinite(prof.intensity) & np.isfinite(prof.variance)
        if ok.sum() >= 2:
            x = prof.intensity[ok]
            f = np.maximum(floor_variance(ctx, x), 1e-12)
            target = prof.variance[ok] - f
            split = colour_split(ctx)
            if std_ratio_to_nominal(ctx, nm)[1] > 1.0 and split is not None and split.intensity is not None and len(split.intensity) >= 2:
                # the noise across the colour, less the little of it a floor along the colour has
                orth = np.exp(np.interp(np.log(np.maximum(x, 1e-6)), np.log(np.maximum(split.intensity, 1e-6)),
                                        np.log(np.maximum(split.orthogonal_by_intensity, 1e-20))))
                target = np.maximum(target, orth - 1.5 * (1.0 - FLOOR_SHARE_RANGE[1]) * f)
            coef = nnls(np.stack([np.ones_like(x), x], -1) / f[:, None], target / f)[0]
            if coef.max() > 0:
                return NoiseModel(float(coef[0]), float(coef[1]), nm.n_pixels)
    x = np.array([float(np.median(ctx.base[ctx.buf.hit])) if ctx.buf.hit.any() else 0.5])
    total = float(nm.variance(x)[0])
    share = max(total - float(floor_variance(ctx, x)[0]), 0.0) / total if total > 0 else 0.0
    share = share if share > 0 else 1e-3
    return NoiseModel(nm.read * share, nm.shot * share, nm.n_pixels)


def measured_noise(ctx: Context) -> NoiseModel:
    """The noise of the training residual at the pixel scale (see :func:`fit_noise`). In 8-bit
    photos, pixels within 2 % of white are left out: clipped highlights have no noise, which
    would read as a response curve that flattens the bright end."""
    if "noise" not in ctx.cache:
        ctx.cache["noise"] = fit_noise(ctx.residual, ctx.base, _noise_pixels(ctx))
    return ctx.cache["noise"]


def _noise_pixels(ctx: Context) -> np.ndarray:
    """``[V, H, W]`` the training views' object pixels the noise is measured on (in 8-bit
    photos without the clipped ones, see :func:`measured_noise`)."""
    valid = ctx.split.train_mask() & ctx.buf.hit
    if not ctx.buf.hdr:
        valid &= ctx.buf.photo.max(-1) < SATURATED
    return valid


SATURATED = 0.98
"""Linear value at or above which an 8-bit photo's pixel counts as clipped."""


def nominal_variance(ctx: Context, x: np.ndarray) -> np.ndarray:
    """Noise variance a nominal capture may have at linear radiance x: shot-like
    ``nominal_shot x`` plus relative ``(nominal_noise x)^2``."""
    x = np.maximum(x, 0.0)
    return ctx.nominal_shot * x + (ctx.nominal_noise * x) ** 2


def floor_variance(ctx: Context, x: np.ndarray) -> np.ndarray:
    """The floor's noise variance at x: the measured noise, capped at the nominal capture's
    (noise beyond that is the ``noise`` effect), plus 8-bit quantisation for LDR photos."""
    var = np.minimum(measured_noise(ctx).variance(x), nominal_variance(ctx, x))
    if not ctx.buf.hdr:
        var = var + quantisation_variance(x)
    return var


def floor_l1(ctx: Context, x: np.ndarray) -> float:
    """The floor's mean absolute error over pixels of linear radiance *x* (``E|n|`` of
    Gaussian noise of :func:`floor_variance`): L_floor of gap closed."""
    return float(np.sqrt(2 / np.pi * floor_variance(ctx, x)).mean())


class PoseError(Effect):
    name = "pose_error"
    SHIFT_PX = 0.35
    """Median per-view motion above 0.35 px that the outline and the whole image agree on
    (:meth:`agreed_motion`)."""

    @staticmethod
    def _grid(ctx):
        """(yy, xx, centre row, centre column, half size) of the image grid, made once per
        context: every warp evaluation of the least-squares fits reads it."""
        if "pose_grid" not in ctx.cache:
            n_v, h, w = ctx.buf.coverage.shape
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
            ctx.cache["pose_grid"] = (yy, xx, (h - 1) / 2, (w - 1) / 2, max(h, w) / 2)
        return ctx.cache["pose_grid"]

    @classmethod
    def _coords(cls, ctx, p):
        """``([2, H, W] sample coordinates, [H, W] displacement px)`` of the affine warp *p*
        (``tx, ty`` px, then the 2 x 2 matrix less the identity, in px at the half-size
        radius) about the image centre."""
        yy, xx, cy, cx, sc = cls._grid(ctx)
        a = np.asarray(p[2:]).reshape(2, 2) / sc + np.eye(2)
        X, Y = xx - cx, yy - cy
        sx = a[0, 0] * X + a[0, 1] * Y + cx + p[0]
        sy = a[1, 0] * X + a[1, 1] * Y + cy + p[1]
        return np.stack([sy, sx]), np.hypot(sx - xx, sy - yy)

    def _fit(self, ctx):
        """Per view, an affine warp (about the image centre) of the object layer and its
        coverage, least squares on the view's fit pixels: for small camera rotations the
        image moves by a near-affine map (a homography). The signature's whole-image warp
        (:meth:`agreed_motion`); the extension refines the cameras themselves
        (:meth:`refine_cameras`)."""
        from scipy import ndimage
        from scipy.optimize import least_squares

        if "pose" in ctx.cache:
            return ctx.cache["pose"]
        buf = ctx.buf
        obj_w = np.empty_like(ctx.obj)
        cov_w = np.empty_like(buf.coverage)
        params, shifts = [], []

        def warp(v, p):
            coords, disp = self._coords(ctx, p)
            o = np.stack([ndimage.map_coordinates(ctx.obj[v, ..., c], coords, order=1, mode="nearest") for c in range(3)], -1)
            c = ndimage.map_coordinates(buf.coverage[v], coords, order=1, mode="nearest")
            return o, c, disp

        for v in range(buf.n_views):
            m = ctx.split.fit_pixels(v)

            def resid(p):
                o, c, _ = warp(v, p)
                img = o + (1.0 - c)[..., None] * buf.background[v]
                return (img - buf.photo[v])[m].reshape(-1)

            sol = least_squares(resid, np.zeros(6), diff_step=1e-3, max_nfev=60, x_scale=np.ones(6))
            o, c, disp = warp(v, sol.x)
            obj_w[v], cov_w[v] = o, c
            params.append(sol.x.round(4).tolist())
            shifts.append(float(np.median(disp[buf.coverage[v] > 0])) if (buf.coverage[v] > 0).any() else 0.0)
        ctx.cache["pose"] = (obj_w, cov_w, params, np.array(shifts))
        return ctx.cache["pose"]

    BAND_PX = 3
    """Half-width of the band about the silhouettes the silhouette warp is fitted on."""
    RIDGE = 0.01
    """Weight of the pull of the silhouette warp to the identity, x sqrt(band pixels), per px
    of a warp parameter (the disc of the tests: a 1.5 px shift reads 1.45-1.58 px)."""

    def _outline_fit(self, ctx, v: int, band: np.ndarray, iters: int = 12) -> tuple[np.ndarray, float]:
        """(warp parameters [6], outline offset px) of view *v* (:meth:`silhouette_motion`).

        The offset first: the model's covered area less the mask's, over the mask's
        perimeter (:func:`invrender.metrics.outline_offset_px`); a motion (a shift, a
        rotation) keeps the area, a surface fitted too fat or too thin does not. The model's
        coverage is moved by it along the outline's normals, and then the warp is fitted by
        Gauss-Newton on the *band* pixels: both outlines blurred alike (a smooth objective;
        the alignment is unchanged), with a weak pull to the identity so the directions an
        outline does not fix (a disc's rotation) stay at zero."""
        from scipy import ndimage

        from ..metrics import outline_offset_px

        buf = ctx.buf
        offset = outline_offset_px(buf.coverage[v], buf.mask[v])
        # the outline's outward normal at each pixel, from a wide blur of the coverage;
        # sampling further out along it shrinks the outline by the offset
        gy, gx = np.gradient(ndimage.gaussian_filter(buf.coverage[v].astype(np.float64), 2.0))
        norm = np.hypot(gx, gy)
        nx, ny = (np.where(norm > 1e-4, -g / np.maximum(norm, 1e-12), 0.0) for g in (gx, gy))
        yy, xx, cy, cx, sc = self._grid(ctx)
        moved = ndimage.map_coordinates(buf.coverage[v].astype(np.float64),
                                        np.stack([yy + offset * ny, xx + offset * nx]), order=1, mode="nearest")
        cov = ndimage.gaussian_filter(moved, 1.0)
        cgy, cgx = np.gradient(cov)
        target = ndimage.gaussian_filter(buf.mask[v].astype(np.float64), 1.0)[band]
        X, Y = (xx - cx)[band] / sc, (yy - cy)[band] / sc
        zero, one = np.zeros_like(X), np.ones_like(X)
        # d(sample x, sample y) / d(tx, ty, a00, a01, a10, a11)
        dx = np.stack([one, zero, X, Y, zero, zero], 1)
        dy = np.stack([zero, one, zero, zero, X, Y], 1)
        reg = self.RIDGE ** 2 * band.sum()
        p = np.zeros(6)
        for _ in range(iters):
            coords = self._coords(ctx, p)[0][:, band]
            r = ndimage.map_coordinates(cov, coords, order=1, mode="nearest") - target
            J = (ndimage.map_coordinates(cgx, coords, order=1, mode="nearest")[:, None] * dx
                 + ndimage.map_coordinates(cgy, coords, order=1, mode="nearest")[:, None] * dy)
            step = np.linalg.solve(J.T @ J + reg * np.eye(6), -(J.T @ r + reg * p))
            p = p + np.clip(step, -2.0, 2.0)  # trust region: 2 px a step
            if np.abs(step).max() < 1e-4:
                break
        return p, offset

    def silhouette_motion(self, ctx) -> dict:
        """Per view, the offset of the model's outline from the photo's mask, and the affine
        warp (as :meth:`_fit`'s) that then carries the model's coverage onto the mask, least
        squares on a band of :attr:`BAND_PX` px about both outlines (the view's fit pixels;
        :meth:`_outline_fit`). Returns the warps ``params [V, 6]``, the offsets
        ``offset_px [V]`` (positive: the model's outline lies outside the mask's), and the
        median motion of the object's pixels under the warp, per view (``shift_px``, the
        signature's).

        This is one of the two warps the signature compares (:meth:`agreed_motion`); the
        other, the whole image's, also aligns a shading the model gets wrong, while a
        camera that is off moves the outline with everything else. The offset is taken
        out first: a fit whose surface lies outside (or inside) the
        true one grows (shrinks) its outline all round, which shifts and rotations do not;
        an affine warp would take it up as a scale and, on an object off the image centre,
        a shift (docs/benchmarks.md, round of 2026-12-17, fourth session)."""
        from scipy import ndimage

        if "pose_silhouette" in ctx.cache:
            return ctx.cache["pose_silhouette"]
        buf = ctx.buf
        params, offsets, valid = [], [], []
        for v in range(buf.n_views):
            inside = buf.mask[v] & (buf.coverage[v] >= 1.0)
            outside = ~buf.mask[v] & (buf.coverage[v] <= 0.0)
            band = (~ndimage.binary_erosion(inside, iterations=self.BAND_PX, border_value=1)
                    & ~ndimage.binary_erosion(outside, iterations=self.BAND_PX, border_value=1)
                    & ctx.split.fit_pixels(v))
            ok = band.sum() >= 24 and (buf.coverage[v] > 0).any()
            p, offset = self._outline_fit(ctx, v, band) if ok else (np.zeros(6), 0.0)
            params.append(p)
            offsets.append(offset)
            valid.append(ok)
        params, valid = np.array(params), np.array(valid)

        def median_motion(p, v):
            disp = self._coords(ctx, p)[1][buf.coverage[v] > 0]
            return float(np.median(disp)) if len(disp) else 0.0

        out = {"params": params, "offset_px": np.array(offsets), "valid": valid,
               "shift_px": np.array([median_motion(p, v) if valid[v] else 0.0 for v, p in enumerate(params)])}
        ctx.cache["pose_silhouette"] = out
        return out

    @classmethod
    def _displacement(cls, ctx, p) -> np.ndarray:
        """``[2, H, W]`` (x, y) pixel displacement of the warp *p*."""
        yy, xx = cls._grid(ctx)[:2]
        coords = cls._coords(ctx, p)[0]
        return np.stack([coords[1] - xx, coords[0] - yy])

    def agreed_motion(self, ctx) -> np.ndarray:
        """``[V]`` per view, the median over the object's pixels of the motion the outline's
        warp and the whole image's warp agree on: d_outline . d_image / max(|d_outline|,
        |d_image|), the smaller motion times the cosine between them (0 when they
        disagree). A camera that is off moves the outline and the shading inside it
        alike; a fit's own error moves them apart. Each alone lets that error through: the
        whole image's warp aligns the shading the model gets wrong (clean ``knot``: 0.26
        px), the outline's the outline's own error (clean ``bowl``: 0.37 px); they agree on
        0.07 and 0.20 px there, and on 1.21 px for ``pose_error`` 0.5x (docs/benchmarks.md,
        round of 2026-12-17, fourth session)."""
        sil = self.silhouette_motion(ctx)
        img_params = self._fit(ctx)[2]
        out = np.zeros(ctx.buf.n_views)
        for v in range(ctx.buf.n_views):
            covered = ctx.buf.coverage[v] > 0
            if not sil["valid"][v] or not covered.any():
                continue
            a = self._displacement(ctx, sil["params"][v])[:, covered]
            b = self._displacement(ctx, img_params[v])[:, covered]
            big = np.maximum(np.maximum(np.hypot(*a), np.hypot(*b)), 1e-9)
            out[v] = float(np.median(np.maximum((a * b).sum(0), 0.0) / big))
        return out

    def signature(self, ctx):
        """The median over the views of :meth:`agreed_motion`; over the held-out views only
        when the fit refined the training views' poses (``ModelBuffers.poses_fitted``: those
        are rendered through the poses fitted to them)."""
        sil = self.silhouette_motion(ctx)
        ok = sil["valid"].copy()
        if ctx.buf.poses_fitted and not ctx.buf.independent:
            ok &= np.isin(np.arange(ctx.buf.n_views), ctx.split.held)
        agreed = self.agreed_motion(ctx)
        s = float(np.median(agreed[ok])) if ok.any() else 0.0
        _, _, _, shading = self._fit(ctx)
        return Signature(s, s > self.SHIFT_PX, {
            "median_shift_px": s, "per_view_shift_px": agreed.round(3).tolist(),
            "outline_median_shift_px": float(np.median(sil["shift_px"][ok])) if ok.any() else 0.0,
            "outline_per_view_shift_px": sil["shift_px"].round(3).tolist(),
            "outline_offset_px": float(np.median(sil["offset_px"][ok])) if ok.any() else 0.0,
            "per_view_outline_offset_px": sil["offset_px"].round(3).tolist(),
            "image_warp_median_shift_px": float(np.median(shading)),
            "image_warp_per_view_shift_px": shading.round(3).tolist()})

    RIGID_RIDGE = 0.002
    """Weight of the pull of each camera correction to zero, x sqrt(residuals), per px of
    image motion (a lateral shift and a rotation about the orthogonal axis differ only by
    the parallax across the object's depth; the pull keeps that direction bounded)."""

    @classmethod
    def _rays(cls, ctx):
        """Per view, what the rigid warp reads, made once per context: ``[V, H, W, 3]`` the
        camera-frame unit rays of the pixels, ``[V, H, W]`` the model's depth along them
        (pixels without a hit take the nearest hit's, so an outline can move onto them), and
        ``[V, 6]`` the px of image motion per unit of each correction (:meth:`camera_correction`)."""
        if "pose_rays" not in ctx.cache:
            from .buffers import _fill_nearest

            buf = ctx.buf
            n_v, h, w = buf.coverage.shape
            yy, xx = cls._grid(ctx)[:2]
            pix = np.stack([xx, yy, np.ones_like(xx)], -1)  # [H, W, 3], the renderer's (col, row, 1)
            depth = _fill_nearest(buf.depth[..., None].astype(np.float64), buf.hit)[..., 0]
            rays, focal, z_ref = [], [], []
            for v in range(n_v):
                d = pix @ np.linalg.inv(buf.K[v]).T
                rays.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
                if not buf.hit[v].any():
                    depth[v] = float(np.linalg.norm(buf.c2w[v, :3, 3]))
                focal.append(float(np.sqrt(abs(np.linalg.det(buf.K[v][:2, :2])))))
                z_hits = (rays[-1] * depth[v][..., None])[buf.hit[v]][:, 2] if buf.hit[v].any() else depth[v].reshape(-1)
                z_ref.append(float(np.median(z_hits)))
            # px of motion per unit of each axis: a turn about x, y and a move along them by
            # the focal length (the move: at the median depth, before the orbit's turn); about
            # and along the optical axis by the half-size radius (a roll or a move closer
            # moves the image by its distance from the centre)
            f, z, r = np.array(focal), np.array(z_ref), max(h, w) / 2
            scale = np.stack([f, f, np.full_like(f, r), f / z, f / z, r / z], 1)
            ctx.cache["pose_rays"] = (np.stack(rays), depth, scale)
        return ctx.cache["pose_rays"]

    @classmethod
    def camera_correction(cls, ctx, v: int, p) -> tuple[np.ndarray, np.ndarray]:
        """``(omega [3], tau_cam [3])`` of the rigid warp's parameters *p*, the convention of
        :class:`invrender.camera.CameraRig`: the corrected camera-to-world rotation is ``R @
        rotvec(omega)``, its centre ``c + R @ tau_cam``.

        *p* (6, each in px of image motion): the camera turned about its x, y and z axes (the
        last at the half-size radius); then its centre moved along x and y while it turns to
        keep looking at the point on its axis at the view's median depth (an orbit, which
        moves the image only by the parallax of depths other than that one; in px of the
        move's motion before the turn), and along z (at the half-size radius). A sideways
        move and a turn image a shallow object almost alike; in these coordinates the photos
        fix the turn, and the orbit only as far as the parallax shows, so the weak pull to no
        correction settles what they leave open."""
        scale = cls._rays(ctx)[2][v]
        q = np.asarray(p, np.float64) / scale
        omega, tau = q[:3].copy(), q[3:]
        z_ref = scale[2] / scale[5]
        omega[0] += tau[1] / z_ref  # the turn that keeps (0, 0, z_ref) on the axis:
        omega[1] -= tau[0] / z_ref  # omega x (0, 0, z_ref) = -tau, sideways
        return omega, tau

    MAX_MOTION_PX = 12.0
    """Bound of each camera correction, px of image motion (:meth:`camera_correction`): a
    pose error is a small motion; the bound keeps a view whose model is wrong in other ways
    from sending its camera away."""
    WARP_ITERS = 1
    """Fixed-point steps of the depth each corrected ray meets the model at (a second one
    changed no reprojection by 0.001 px on the test's sphere)."""

    @classmethod
    def _rigid_warp(cls, ctx, v: int, p, layers, at: np.ndarray | None = None):
        """*layers* (each ``[H, W, ...]`` of view *v*) as the camera corrected by *p* would see
        them (:meth:`camera_correction`), and the image motion px: at every pixel, or
        (``[N, ...]``) at the pixels of the ``[H, W]`` mask *at*. A pixel of the corrected
        camera, along its ray ``d`` at depth ``t``, is the point ``X = rotvec(omega) t d +
        tau_cam`` in the written camera's frame, which images it at ``K X``; ``t`` starts at
        the model's depth at the same pixel and is then the distance to the model's surface
        point seen there (:attr:`WARP_ITERS` times; exact for the identity). The layers are
        sampled there (bilinear)."""
        from scipy import ndimage
        from scipy.spatial.transform import Rotation

        rays, depth, _ = cls._rays(ctx)
        yy, xx = cls._grid(ctx)[:2]
        sel = (slice(None), slice(None)) if at is None else np.nonzero(at)
        Kv = ctx.buf.K[v]
        Kinv = np.linalg.inv(Kv)
        omega, tau = cls.camera_correction(ctx, v, p)
        d = rays[v][sel] @ Rotation.from_rotvec(omega).as_matrix().T  # the corrected rays, written frame
        t = depth[v][sel]

        def project(X):
            u = X @ Kv.T
            z = np.where(np.abs(u[..., 2]) > 1e-9, u[..., 2], 1e-9)
            return u[..., 0] / z, u[..., 1] / z

        col, row = project(t[..., None] * d + tau)
        for _ in range(cls.WARP_ITERS):
            seen = ndimage.map_coordinates(depth[v], np.stack([row, col]), order=1, mode="nearest")
            q = np.stack([col, row, np.ones_like(col)], -1) @ Kinv.T
            Q = q / np.linalg.norm(q, axis=-1, keepdims=True) * seen[..., None]
            t = np.linalg.norm(Q - tau, axis=-1)
            col, row = project(t[..., None] * d + tau)
        coords = np.stack([row, col])
        out = []
        for layer in layers:
            if layer.ndim == 2:
                out.append(ndimage.map_coordinates(layer, coords, order=1, mode="nearest"))
            else:
                out.append(np.stack([ndimage.map_coordinates(layer[..., c], coords, order=1, mode="nearest")
                                     for c in range(layer.shape[-1])], -1))
        return out, np.hypot(col - xx[sel], row - yy[sel])

    def refine_cameras(self, ctx):
        """Camera refinement with the model held fixed, per view: the 6-DoF correction of the
        written camera (a rotation and a move of its centre) under which the model's object
        layer and coverage best match the photo, least squares on the view's fit pixels
        (:meth:`_rigid_warp`, with a weak pull to no correction, within
        :attr:`MAX_MOTION_PX`), the view's per-channel gain of the object profiled out (so
        that its exposure or colour cast is not matched by moving its camera). Unlike the
        affine warp of the signature it has the parallax of a moved camera and none of the
        shears no camera makes. Returns ``(obj [V, H, W, 3], coverage [V, H, W], per view:
        {rotation_deg, translation, omega, tau_world, median_motion_px}, [V] median motion
        px)``; the translation is in the normalised frame (the bounding sphere's radius 1)."""
        from scipy.optimize import least_squares

        if "pose_rigid" in ctx.cache:
            return ctx.cache["pose_rigid"]
        buf = ctx.buf
        obj_w = np.empty_like(ctx.obj)
        cov_w = np.empty_like(buf.coverage)
        per_view, shifts = [], []
        for v in range(buf.n_views):
            m = ctx.split.fit_pixels(v)
            ridge = self.RIGID_RIDGE * np.sqrt(3.0 * max(int(m.sum()), 1))

            bg, photo = buf.background[v][m], buf.photo[v][m]

            def resid(p):
                (o, c), _ = self._rigid_warp(ctx, v, p, (ctx.obj[v], buf.coverage[v]), at=m)
                target = photo - (1.0 - c)[..., None] * bg
                # the view's best per-channel gain of the object, profiled out: a brightness
                # the model gets wrong in this view (an exposure, a colour cast) moves no camera
                gain = (o * target).sum(0) / np.maximum((o * o).sum(0), 1e-12)
                return np.concatenate([(o * gain - target).reshape(-1), ridge * np.asarray(p)])

            sol = least_squares(resid, np.zeros(6), diff_step=1e-3, max_nfev=60, x_scale=np.ones(6),
                                bounds=(-self.MAX_MOTION_PX, self.MAX_MOTION_PX))
            (o, c), disp = self._rigid_warp(ctx, v, sol.x, (ctx.obj[v], buf.coverage[v]))
            obj_w[v], cov_w[v] = o, c
            omega, tau_cam = self.camera_correction(ctx, v, sol.x)
            covered = buf.coverage[v] > 0
            shift = float(np.median(disp[covered])) if covered.any() else 0.0
            shifts.append(shift)
            per_view.append({"rotation_deg": round(float(np.degrees(np.linalg.norm(omega))), 4),
                             "translation": round(float(np.linalg.norm(tau_cam)), 5),
                             "omega": omega.round(6).tolist(),
                             "tau_world": (buf.c2w[v, :3, :3] @ tau_cam).round(6).tolist(),
                             "median_motion_px": round(shift, 3)})
        ctx.cache["pose_rigid"] = (obj_w, cov_w, per_view, np.array(shifts))
        return ctx.cache["pose_rigid"]

    @staticmethod
    def refined_c2w(buf: ModelBuffers, per_view: list[dict]) -> np.ndarray:
        """``[V, 4, 4]`` the written cameras (normalised frame) with :meth:`refine_cameras`'s
        corrections applied."""
        from ..camera.pinhole import apply_pose_corrections

        return apply_pose_corrections(buf.c2w, [c["omega"] for c in per_view], [c["tau_world"] for c in per_view])

    def extend(self, ctx):
        """Camera refinement (:meth:`refine_cameras`), then a per-channel gain."""
        obj_w, cov_w, per_view, shifts = self.refine_cameras(ctx)
        obj_w, g = refit_gain(ctx, obj_w, cov_w)
        pred = ctx.image(obj_w, cov_w)
        rot = np.array([c["rotation_deg"] for c in per_view])
        return Extension(pred, {"cameras": per_view, "median_rotation_deg": round(float(np.median(rot)), 4),
                                "median_translation": round(float(np.median([c["translation"] for c in per_view])), 5),
                                "per_view_shift_px": shifts.round(3).tolist(),
                                "rgb_gain": g.round(4).tolist()}, where=change_beyond_gain(ctx, pred, g))


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    from scipy import ndimage

    if sigma <= 0:
        return img
    s = (0, sigma, sigma) + ((0,) if img.ndim == 4 else ())
    return ndimage.gaussian_filter(img, s, mode="nearest")


class Defocus(Effect):
    name = "defocus"
    SIGMAS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0)

    def _stack(self, ctx):
        if "blur_stack" not in ctx.cache:
            ctx.cache["blur_stack"] = [(_blur(ctx.obj, s), _blur(ctx.buf.coverage, s)) for s in self.SIGMAS]
        return ctx.cache["blur_stack"]

    FOCUS_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)
    """Candidate focus planes between the view's near and far object depth (its 2nd and 98th
    percentiles over the hit pixels), besides the distance to the bounding sphere's centre."""

    @classmethod
    def focus_candidates(cls, ctx) -> dict[str, np.ndarray]:
        """``{rule: [V] focus distance}`` (normalised units) the fit chooses from. A camera
        focuses somewhere on the object: on its centre (``centre``, an orbiting rig's usual
        choice: the bounding sphere's centre) or at a depth between its nearest and farthest
        visible points. The visible depths' median alone sits in front of the centre (only
        the near side of the object is seen): on the default scene's 1x defocus capture, a
        lens focused there fitted worse than a uniform blur."""
        buf = ctx.buf
        near, far = np.ones(buf.n_views), np.ones(buf.n_views)
        for v in range(buf.n_views):
            if buf.hit[v].any():
                near[v], far[v] = np.percentile(buf.depth[v][buf.hit[v]], (2.0, 98.0))
        out = {f"depth fraction {f:g}": near + f * (far - near) for f in cls.FOCUS_FRACTIONS}
        out["centre"] = np.maximum(np.linalg.norm(buf.c2w[:, :3, 3], axis=-1), 1e-3)
        return out

    def _blend(self, ctx, smap: np.ndarray, at) -> tuple[np.ndarray, np.ndarray]:
        """The object layer and coverage blurred by a per-pixel sigma *smap*, by linear
        interpolation in the blur stack, at the pixels *at* (an index into ``[V, H, W]``,
        ``Ellipsis`` for all; *smap* has their shape)."""
        stack = self._stack(ctx)
        sig = np.array(self.SIGMAS)
        smap = np.clip(smap, 0, sig[-1])
        i = np.clip(np.searchsorted(sig, smap) - 1, 0, len(sig) - 2)
        t = (smap - sig[i]) / (sig[i + 1] - sig[i])
        obj = np.zeros(smap.shape + (3,), np.float32)
        cov = np.zeros(smap.shape, np.float32)
        for k in range(len(sig) - 1):
            sel = i == k
            if not sel.any():
                continue
            wk, wk1 = np.where(sel, 1.0 - t, 0.0), np.where(sel, t, 0.0)
            obj += wk[..., None] * stack[k][0][at] + wk1[..., None] * stack[k + 1][0][at]
            cov += wk * stack[k][1][at] + wk1 * stack[k + 1][1][at]
        return obj, cov

    def _fit(self, ctx):
        """Thin-lens blur: sigma(x) = s0 + s1 |1 - z_f / z| (the circle of confusion of a lens
        focused at z_f, in pixels, is proportional to |1 - z_f / z|), applied to the object
        layer and its coverage (a blurred foreground over the background), by interpolation in
        a stack of Gaussian blurs. The focus z_f (one rule of :meth:`focus_candidates` for
        every view) and (s0, s1) by grid search on the training views' L1: first each focus
        with a pure lens blur (s0 = 0), then (s0, s1) on a finer grid at the best focus,
        whose s1 = 0 row is a uniform blur."""
        if "defocus" in ctx.cache:
            return ctx.cache["defocus"]
        buf = ctx.buf
        tm = ctx.split.train_mask()
        at = np.nonzero(tm)
        photo, bg = buf.photo[at], buf.background[at]
        depth = np.maximum(buf.depth, 1e-3)
        focus = self.focus_candidates(ctx)

        def coc(zf):
            return np.abs(1.0 - zf[:, None, None] / depth)

        cocs = {rule: coc(zf)[at] for rule, zf in focus.items()}
        tried: dict = {}

        def err(rule, s0, s1):
            key = (rule if s1 > 0 else None, s0, s1)  # a uniform blur has no focus
            if key not in tried:
                o, c = self._blend(ctx, s0 + s1 * cocs[rule], at)
                tried[key] = float(np.abs(photo - (o + (1.0 - c[..., None]) * bg)).mean())
            return tried[key]

        coarse = [(err(rule, 0.0, s1), rule) for rule in focus for s1 in (2.0, 4.0, 8.0, 16.0)]
        rule = min(coarse)[1]
        grid = [(err(rule, s0, s1), s0, s1) for s0 in (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0)
                for s1 in (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)]
        e, s0, s1 = min(grid)
        if s1 == 0:
            rule = None
        smap = s0 + s1 * coc(focus[rule]) if rule is not None else np.full(buf.depth.shape, s0)
        obj, cov = self._blend(ctx, smap, Ellipsis)
        best = (e, s0, s1, rule, None if rule is None else focus[rule], obj, cov)
        ctx.cache["defocus"] = best
        return best

    FOOTPRINT_SLACK_PX = 0.5
    """A uniform blur (no depth dependence) no wider than this is no evidence of a lens: the
    model's own pixel footprint (``DiagnoseConfig.pixel_filter_sigma``, 0.5 px, Mitsuba's
    default film filter) is that uncertain. The clean ``knot``'s own fit matches its photos
    best with a 0.7-px footprint, an extra uniform blur of sqrt(0.7^2 - 0.5^2) = 0.49 px
    (docs/benchmarks.md, "Pixel footprint"); the clean ``bunny``'s own fit closed 3 % of its
    held-out gap with a uniform 0.25-px blur, and its other clean capture 1.8 %."""

    def signature(self, ctx):
        # the residual against what a 1-px blur changes, in the silhouette band and within 4 px of it
        from .where import silhouette_distance

        ob, cb = self._stack(ctx)[2]
        change = luminance(ctx.image(ob, cb) - ctx.base)
        band = ctx.split.train_mask() & (silhouette_distance(ctx.buf.mask) <= 3.0)
        c = corr(luminance(ctx.residual)[band], change[band]) if band.any() else 0.0
        _, s0, s1, *_ = self._fit(ctx)
        within = bool(s1 == 0 and s0 <= self.FOOTPRINT_SLACK_PX)
        return Signature(c, c > CORRELATION_SUPPORT and not within,
                         {"silhouette_correlation_with_blur": c, "uniform_blur_within_footprint": within,
                          "sigma0_px": s0, "sigma_coc_px": s1})

    def extend(self, ctx):
        e, s0, s1, rule, zf, obj, cov = self._fit(ctx)
        obj, g = refit_gain(ctx, obj, cov)
        pred = ctx.image(obj, cov)
        return Extension(pred, {"sigma0_px": s0, "sigma_coc_px": s1, "focus": rule,
                                "focus_distance": None if zf is None else zf.round(4).tolist(),
                                "rgb_gain": g.round(4).tolist(),
                                "model": "sigma = sigma0 + sigma_coc |1 - z_focus / z| (normalised units)"},
                         where=change_beyond_gain(ctx, pred, g))


class Subsurface(Effect):
    name = "subsurface"
    SIGMAS = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0)
    """Diffusion radii (pixels) the extension tries."""

    def _smooth(self, ctx, sigma, layer="radiance"):
        """A buffer layer (``radiance`` or ``diffuse``) diffused within the object."""
        return self._smooth_layer(ctx, getattr(ctx.buf, layer), sigma, layer)

    RADIUS_OVER_EDGE_BLUR = 2.0
    """When the silhouette itself is blurred (light found outside it), the diffusion radius
    must exceed this multiple of the silhouette's blur: a lens blurs the inside of the object
    and its outline alike, light under the surface widens only the inside."""

    def signature(self, ctx):
        m = ctx.split.train_mask() & _interior(ctx)
        change = luminance(self._smooth(ctx, 2.0) - ctx.buf.radiance)
        c = corr(luminance(ctx.residual)[m], change[m]) if m.any() else 0.0
        spill = light_outside_silhouette(ctx)
        sigma = self._fit(ctx)[0]
        # Light that enters the surface leaves it inside the object's outline, so diffusion
        # puts none outside the silhouette; a blur of the image does. Where the photos have
        # light outside it, a diffusion no wider than that blur is the blur (the shared `bowl`
        # defocus capture: light 2 px out, an edge blur of about 0.6 px, a "diffusion" of 1 px).
        # The smallest radius tried stands for any blur up to it, so it is never wider.
        like_edge = spill["significant"] and sigma <= max(self.RADIUS_OVER_EDGE_BLUR * spill["edge_sigma_px"],
                                                          self.SIGMAS[0])
        # A fit to photos of a translucent object bakes the diffusion into its albedo, which
        # takes the blur's correlation away (own-fit `knot` subsurface 1x: 0.105). What it
        # cannot bake is a look that changes with the side the object is seen from: light
        # through thin parts shows from the far side of the light, so the whole object is
        # brighter or darker from one side by more than the reflectance model predicts. Per-view
        # gains that spread beyond a fitted model's own error and that the viewpoint predicts
        # (that one: 0.13 stops, R^2 0.96; the own-fit clean, interreflection, tone-curve and
        # near-light captures: 0.014-0.018 stops) support the diffusion as well.
        _, spread, r2 = Exposure.gain_spread(ctx)
        view_dependent = spread > Exposure.GAIN_STD_STOPS and follows_viewpoint(r2)
        return Signature(c, (c > CORRELATION_SUPPORT or view_dependent) and not like_edge,
                         {"interior_correlation_with_diffusion": c, "view_dependent_look": view_dependent,
                          "per_view_stops_std": spread, "gain_view_direction_r2": r2,
                          "diffusion_sigma_px": sigma,
                          "light_outside_silhouette": spill["fraction"], "light_outside_silhouette_p": spill["p"],
                          "views_with_light_outside_silhouette": spill["views_positive"],
                          "silhouette_blur_sigma_px": spill["edge_sigma_px"]})

    LAYERS = ("surface", "diffused", "medium", "through", "specular")
    """The extension's layers, each weighted per channel (``>= 0``): ``surface`` D, the
    model's diffuse part; ``diffused`` G_sigma * D, the light that enters and leaves with the
    surface's colour; ``medium`` G_sigma * E, light diffused deep enough to take the medium's
    colour instead of the surface texture (E = D / (albedo (1 - metallic)), the diffuse
    shading); ``through`` E(-n), light that entered the far side of a thin part; ``specular``
    S, the boundary's reflection, kept sharp."""

    def _fit(self, ctx):
        """(sigma, weights ``[3, 5]`` per channel and layer, object layer ``[pixels, 3]``):
        the diffusion extension, computed once (see :meth:`extend`)."""
        if "sss_fit" in ctx.cache:
            return ctx.cache["sss_fit"]
        rows = np.flatnonzero((ctx.split.train_mask() & (ctx.buf.coverage > 0)).reshape(-1))
        sub = rows[::3]
        t = ctx.target_obj.reshape(-1, 3)
        shading = diffuse_shading(ctx.buf)
        fixed = {"surface": (ctx.cov * ctx.buf.diffuse).reshape(-1, 3),
                 "through": (ctx.cov * back_shading(ctx, shading)).reshape(-1, 3),
                 "specular": (ctx.cov * ctx.buf.specular).reshape(-1, 3)}

        def layers(sigma, at=slice(None)):
            """``[5, pixels, 3]`` the layers at diffusion radius *sigma* (px), at pixels *at*."""
            return np.stack([fixed["surface"][at], self._blurred_diffuse(ctx, sigma)[at],
                             (ctx.cov * self._smooth_layer(ctx, shading, sigma, "shading")).reshape(-1, 3)[at],
                             fixed["through"][at], fixed["specular"][at]])

        def solve(L, at):
            """``[3, 5]`` per-channel non-negative L1 weights of layers *L* (taken at *at*)."""
            return np.stack([l1_nnls(L[:, :, c].T, t[at, c]) for c in range(3)])

        best = None
        for s in self.SIGMAS:
            L = layers(s, sub)
            W = solve(L, sub)
            e = float(np.abs(t[sub] - np.einsum("lpc,cl->pc", L, W)).mean())
            if best is None or e < best[0]:
                best = (e, s)
        s = best[1]
        L = layers(s)
        W = solve(L[:, rows], rows)
        ctx.cache["sss_fit"] = (s, W, np.einsum("lpc,cl->pc", L, W))
        return ctx.cache["sss_fit"]

    def _smooth_layer(self, ctx, x, sigma, key):
        """Normalised convolution of an ``[V, H, W, 3]`` array within the object, cached
        under *key*: light diffusing under the surface, not across the silhouette."""
        k = f"sss-{key}-{sigma}"
        if k not in ctx.cache:
            hit = ctx.buf.hit.astype(np.float32)
            num = _blur(x * hit[..., None], sigma)
            den = _blur(hit, sigma)[..., None]
            inside = (ctx.buf.hit[..., None]) & (den > 1e-3)
            ctx.cache[k] = np.where(inside, num / np.maximum(den, 1e-3), x)
        return ctx.cache[k]

    def _blurred_diffuse(self, ctx, sigma):
        """``[pixels, 3]`` cov x G_sigma * D."""
        return (ctx.cov * self._smooth(ctx, sigma, "diffuse")).reshape(-1, 3)

    def extend(self, ctx):
        """Diffusion approximation in screen space, with light through thin parts. Inside
        the object, radiance = sum over :attr:`LAYERS` of per-channel weights >= 0 times the
        layer: light that enters the surface spreads under it (blurred diffuse part and
        blurred shading), part of it reaches the near side from the far side (the shading
        of the opposite normal), and the reflection at the boundary stays sharp. sigma by
        grid search on a third of the training pixels; the weights by non-negative L1 on the
        training views (the medium's colour, how much of the light diffuses, the
        boundary's reflectance)."""
        s, W, x = self._fit(ctx)
        obj = x.reshape(ctx.obj.shape)
        return Extension(ctx.image(obj), {"sigma_px": s, "layers": list(self.LAYERS),
                                          "rgb_weights": {name: W[:, j].round(4).tolist()
                                                          for j, name in enumerate(self.LAYERS)}})


def diffuse_shading(buf: ModelBuffers) -> np.ndarray:
    """``[V, H, W, 3]`` the model's diffuse shading E = D / (albedo (1 - metallic)): its
    diffuse part without the surface's colour (0 off the object and where that colour is
    below 0.02, where the division is unreliable)."""
    colour = buf.albedo * (1.0 - buf.metallic[..., None])
    ok = buf.hit[..., None] & (colour > 0.02)
    return np.where(ok, buf.diffuse / np.maximum(colour, 0.02), 0.0)


def shading_sh(ctx: Context, shading: np.ndarray) -> np.ndarray:
    """``[9, 3]`` degree-2 real spherical-harmonic fit of the diffuse shading as a function
    of the normal, on the training views' object pixels. Lambertian irradiance is almost
    exactly a degree-2 function of the normal (Ramamoorthi and Hanrahan 2001); shadows and
    the Burley terms are what the fit leaves out."""
    m = ctx.split.train_mask() & ctx.buf.hit & (shading > 0).all(-1)
    if m.sum() < 9:
        return np.zeros((9, 3))
    return np.linalg.lstsq(_direction_basis(ctx.buf.normal[m], 2), shading[m], rcond=None)[0]


def back_shading(ctx: Context, shading: np.ndarray) -> np.ndarray:
    """``[V, H, W, 3]`` the diffuse shading of the opposite normal, E(-n), from
    :func:`shading_sh`: the light that falls on the far side of the surface (0 off the
    object)."""
    coef = shading_sh(ctx, shading)
    n = ctx.buf.normal.reshape(-1, 3)
    e = np.maximum(_direction_basis(-n, 2) @ coef, 0.0).reshape(shading.shape)
    return np.where(ctx.buf.hit[..., None], e, 0.0)


BAKED_CELL = 0.05
"""Edge of the surface cells (normalised units: the object lies in the unit sphere) over
which :func:`baked_gain_slope` averages the fitted albedo. A cell gathers one patch of the
surface from every view that saw it, so the statistic treats the albedo as the function on
the surface that it is, not once per pixel of each view (0.1 gives the same slopes within
0.07 on the `knot`)."""
BAKED_SLOPE = 0.5
"""An absorbed effect is supported when the fitted albedo follows its predicted gain at a
slope above this (:func:`baked_gain_slope`), by :data:`BAKED_SIGNIFICANCE` standard errors:
a slope above 1/2 is where dividing the gain out leaves the albedo flatter within each
material than the fit left it, the albedo then owes more to the light than to the
surface. Measured on own fits of the `knot` (docs/benchmarks.md): clean -0.06 +- 0.03 and
-0.13 +- 0.04, tone curve 0.5x 0.08 +- 0.05, near light 1x 0.04 +- 0.09; interreflection
0.5x 0.95 +- 0.12 and 1x 0.90 +- 0.11."""
BAKED_SIGNIFICANCE = 2.0
BAKED_BLOCK = 0.25
"""Edge of the coarse surface blocks left out in turn by the jackknife of
:func:`baked_gain_slope`: the fitted albedo is smooth over a few cells, so cells are not
independent samples, blocks nearly are."""


def chroma_clusters(albedo: np.ndarray, k: int = 3, seed: int = 0) -> np.ndarray:
    """``[N]`` int: k-means cluster of the chromaticity of the albedos ``[N, 3]``. Light
    that a fit baked into its albedo scales its brightness far more than its colour, so the
    chromaticity still tells the object's materials apart where the brightness does not."""
    chroma = albedo / np.maximum(albedo.sum(-1, keepdims=True), 1e-6)
    return kmeans_labels(chroma[:, :2], k, seed)


@dataclass
class MaterialCells:
    """Pixels gathered into surface cells (:data:`BAKED_CELL`) within each material
    (:func:`chroma_clusters` of the fitted albedo): the fitted albedo as the function on the
    surface that it is, seen once per patch, not once per pixel of each view."""

    index: np.ndarray
    """``[n_pixels]`` the cell of each pixel (into the kept cells; -1: a dropped cell)."""
    count: np.ndarray
    """``[n_cells]`` pixels per kept cell (at least 3)."""
    material: np.ndarray
    """``[n_cells]`` the cell's material cluster."""
    block: np.ndarray
    """``[n_cells]`` the coarse block (:data:`BAKED_BLOCK`) the jackknife leaves out in turn."""

    @classmethod
    def of(cls, p_norm: np.ndarray, albedo: np.ndarray) -> MaterialCells:
        """Cells of the pixels at normalised positions *p_norm* ``[N, 3]`` with fitted albedos ``[N, 3]``."""
        mat = chroma_clusters(albedo)
        keys = np.concatenate([np.floor(p_norm / BAKED_CELL).astype(np.int64), mat[:, None]], 1)
        _, inv, count = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        cell_mat = np.zeros(len(count), np.int64)
        cell_mat[inv] = mat
        cell_block = np.zeros((len(count), 3), np.int64)
        cell_block[inv] = np.floor(p_norm / BAKED_BLOCK).astype(np.int64)
        keep = count >= 3  # a patch seen in at least 3 pixels
        renumber = np.full(len(count), -1, np.int64)
        renumber[keep] = np.arange(int(keep.sum()))
        block = np.unique(cell_block[keep], axis=0, return_inverse=True)[1].reshape(-1) if keep.any() \
            else np.zeros(0, np.int64)
        return cls(renumber[inv], count[keep], cell_mat[keep], block)

    def mean(self, values: np.ndarray) -> np.ndarray:
        """``[n_cells, ...]`` the mean of per-pixel *values* ``[N, ...]`` over each cell."""
        ok = self.index >= 0
        flat = values.reshape(len(values), -1)[ok]
        out = np.stack([np.bincount(self.index[ok], flat[:, j], minlength=len(self.count)) for j in range(flat.shape[1])], -1)
        return (out / self.count[:, None]).reshape(len(self.count), *values.shape[1:])

    def demeaned(self, values: np.ndarray) -> np.ndarray:
        """*values* ``[n_cells, ...]`` less their mean over the cells of the same material."""
        out = values.astype(np.float64).copy()
        for j in np.unique(self.material):
            s = self.material == j
            out[s] -= out[s].mean(0)
        return out

    def material_means(self, values: np.ndarray) -> np.ndarray:
        """``[n_cells, ...]`` each cell's material mean of *values* ``[n_cells, ...]``."""
        return values - self.demeaned(values)

    def locally_demeaned(self, values: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
        """*values* ``[n_cells, ...]`` less their mean over the cells of the same material whose
        centres ``[n_cells, 3]`` lie within *radius* of the cell's (itself included): what
        varies over the surface faster than that scale."""
        from scipy.sparse import coo_matrix
        from scipy.spatial import cKDTree

        n = len(self.count)
        pairs = cKDTree(centres).query_pairs(radius, output_type="ndarray")
        pairs = pairs[self.material[pairs[:, 0]] == self.material[pairs[:, 1]]]
        rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
        cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
        near = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
        flat = values.reshape(n, -1).astype(np.float64)
        local = (near @ flat) / np.asarray(near.sum(1))
        return (flat - local).reshape(values.shape)


def _partial_slope(gram: np.ndarray) -> tuple[float, float] | None:
    """(slope, partial correlation) of y on x with the controls held fixed, from the Gram
    matrix ``[2 + k, 2 + k]`` of the columns (x, y, controls...); None where x has no
    variation of its own beyond the controls."""
    g_cc = gram[2:, 2:]
    proj = np.linalg.pinv(g_cc) @ gram[2:, :2] if len(g_cc) else np.zeros((0, 2))
    resid = gram[:2, :2] - gram[:2, 2:] @ proj  # [[x'Mx, x'My], [y'Mx, y'My]]
    if resid[0, 0] <= 1e-12 * max(gram[0, 0], 1e-300) or resid[1, 1] <= 0:
        return None
    return float(resid[0, 1] / resid[0, 0]), float(resid[0, 1] / np.sqrt(resid[0, 0] * resid[1, 1]))


def jackknife_se(values: np.ndarray) -> float | None:
    """The delete-one jackknife's standard error of the estimates *values* ``[n]`` (None under 3)."""
    n = len(values)
    return float(np.sqrt((n - 1) / n * ((values - values.mean()) ** 2).sum())) if n > 2 else None


def baked_gain_slope(ctx: Context, log_gain: np.ndarray, m: np.ndarray,
                     controls: np.ndarray | None = None) -> dict:
    """How much of the fitted albedo follows a predicted log gain *log_gain* ``[V, H, W]``
    (at the pixels *m*). A fit that baked some light into its albedo has log rho' = log rho
    + log_gain wherever that light falls, so within one material the albedo rises with the
    gain at slope 1; an albedo that owes nothing to it has slope 0.

    Over surface cells within each material (:class:`MaterialCells`), the least-squares
    slope of log luminance(albedo) on the gain and the correlation, each with its standard
    error (jackknife over the blocks of :data:`BAKED_BLOCK`), and ``flatter``: the albedo's
    variance within materials with the gain divided out, over its variance as fitted. Below
    1 (a slope above 1/2), the albedo is flatter without the light than with it.

    *controls* ``[V, H, W, C]``: what else the albedo may follow, held fixed in the
    regression (log a = slope g + C c within each material): the slope is then the
    albedo's change with the part of the gain that the controls do not predict (still 1
    where the light was baked in), and the correlation is the partial one."""
    b = ctx.buf
    alb = b.albedo[m]
    a = np.log(np.maximum(luminance(alb), 1e-3))
    g = log_gain[m]
    out = {"slope": 0.0, "slope_se": None, "correlation": 0.0, "correlation_se": None, "flatter": 1.0,
           "cells": 0}  # not measurable
    if len(a) < 100:
        return out
    C = np.zeros((len(a), 0)) if controls is None else controls[m].reshape(len(a), -1)
    cells = MaterialCells.of(b.p_norm[m], alb)
    if len(cells.count) < 30:
        return out
    cell_a = cells.demeaned(cells.mean(a))
    cell_g = cells.demeaned(cells.mean(g))
    cell_c = cells.demeaned(cells.mean(C)) if C.shape[1] else np.zeros((len(cells.count), 0))

    def partial(s) -> tuple[np.ndarray, np.ndarray]:
        """The albedo and the gain over the cells *s*, the controls' part taken out."""
        g_s, a_s = cell_g[s], cell_a[s]
        if cell_c.shape[1]:
            c_s = cell_c[s]
            g_s = g_s - c_s @ np.linalg.lstsq(c_s, g_s, rcond=None)[0]
            a_s = a_s - c_s @ np.linalg.lstsq(c_s, a_s, rcond=None)[0]
        return a_s, g_s

    def slope_of(s) -> tuple[float, float] | None:
        """(slope, correlation) over the cells *s*; None where the gain has no variation of its own there."""
        a_s, g_s = partial(s)
        d = float(g_s @ g_s)
        return (float(g_s @ a_s) / d, corr(a_s, g_s)) if d > 1e-12 else None

    everywhere = np.ones(len(cell_a), bool)
    whole = slope_of(everywhere)
    if whole is None:
        return out
    n_blocks = int(cells.block.max()) + 1
    jack = np.asarray([j for j in (slope_of(cells.block != k) for k in range(n_blocks)) if j is not None]).reshape(-1, 2)
    cell_a, cell_g = partial(everywhere)
    return {"slope": whole[0], "slope_se": jackknife_se(jack[:, 0]), "correlation": whole[1],
            "correlation_se": jackknife_se(jack[:, 1]),
            "flatter": float(((cell_a - cell_g) ** 2).sum() / max(float(cell_a @ cell_a), 1e-12)),
            "cells": int(len(cell_a)), "blocks": n_blocks}


class Interreflection(Effect):
    name = "interreflection"
    needs = "pathtraced"

    def signature(self, ctx):
        m = ctx.split.train_mask() & _interior(ctx)
        ind = luminance(ctx.layers.full - ctx.layers.direct)
        c = corr(luminance(ctx.residual)[m], ind[m]) if m.any() else 0.0
        alb = luminance(ctx.buf.albedo)
        cav = (1.0 - ctx.buf.ambient_occlusion) * alb
        c_cav = corr(luminance(ctx.residual)[m], cav[m]) if m.any() else 0.0
        # On a diffuse surface under one light, indirect light is indistinguishable from a
        # brighter albedo (rho (E_d + E_i) = rho' E_d with rho' = rho (1 + E_i / E_d)), so a
        # fit to the photos bakes it in and leaves no residual. What it leaves is in the
        # fitted albedo: brighter where the indirect-to-direct ratio is high. Reported, not
        # scored (the verdict needs a held-out shrink, which a baked effect does not give).
        direct = luminance(ctx.layers.direct)
        log_gain = np.log1p(np.maximum(ind / np.maximum(direct, 1e-4), 0.0))
        c_baked = corr(np.log(np.maximum(alb, 1e-3))[m], log_gain[m]) if m.any() else 0.0
        baked = baked_gain_slope(ctx, log_gain, m & (alb > 0.02) & (direct > 1e-3))
        se = baked["slope_se"]
        absorbed = {"supported": se is not None and baked["slope"] > BAKED_SLOPE + BAKED_SIGNIFICANCE * se,
                    "statistic": "albedo_follows_indirect_gain", "value": baked["slope"], "se": se,
                    "bar": BAKED_SLOPE,
                    "reason": (f"absorbed by the fit: no effect closes the held-out gap, but within each material "
                               f"the fitted albedo rises with the model's own indirect-to-direct gain log(1 + I/D) "
                               f"at slope {baked['slope']:.2f} +- {se or 0.0:.2f} (1 where indirect light "
                               f"was baked into the albedo, 0 where none was): the fit took interreflection for "
                               f"surface colour, and the albedo is flatter with it divided out")}
        return Signature(c, c > CORRELATION_SUPPORT, {"correlation_with_indirect": c,
                                                      "correlation_with_cavity_x_albedo": c_cav,
                                                      "albedo_correlation_with_indirect_ratio": c_baked,
                                                      "albedo_follows_indirect_gain": baked}, absorbed=absorbed)

    def extend(self, ctx):
        """Object layer + alpha x (path traced with more bounces - direct), alpha >= 0 and a
        gain per channel, least squares on the training views."""
        ind = ctx.layers.full - ctx.layers.direct
        tm = ctx.split.train_mask() & (ctx.buf.coverage > 0)
        t = ctx.target_obj
        coef = np.zeros((3, 2))
        for c in range(3):
            A = np.stack([ctx.obj[..., c][tm], ind[..., c][tm]], -1)
            coef[c] = l1_lstsq(A, t[..., c][tm], nonneg=(1,))
        pred = ctx.image(ctx.obj * coef[:, 0] + ind * coef[:, 1])
        return Extension(pred, {"rgb_gain": coef[:, 0].round(4).tolist(),
                                "indirect_weight": coef[:, 1].round(4).tolist(),
                                "bounces": "see pathtraced layers"},
                         where=change_beyond_gain(ctx, pred, coef[:, 0]),
                         absorbed_where=np.maximum(luminance(ctx.cov * ind), 0.0))


ANISOTROPY_SUPPORT = 0.08
"""Support threshold of the anisotropy signature (a partial correlation), below the generic
:data:`CORRELATION_SUPPORT`: brushed anisotropy reshapes highlights that are a few percent
of the image, so even a true one is a small part of the residual (1x on the `knot`, shared
fit: 0.11; the capture's true change correlates with the residual at 0.21 at best).
Measured on the residuals of clean captures, 0.01 (`knot`) and 0.05 (`bowl`), and of the
other effects' captures, 0.05 at most (docs/benchmarks.md). With the fields along the axes
as well (sixteenth session), on own fits of the `knot`: clean 0.009 and 0.021, the near
light, vignetting, tone curve and interreflection captures 0.011-0.037, anisotropy 0.5x
0.032 and 1x 0.106. The extension has one weight beyond the gain and must still close the
held-out gap beyond the scale refit to be the verdict."""


class Anisotropy(Effect):
    """Brushed anisotropy: the fitted specular lobe made anisotropic (Mitsuba principled's
    ``anisotropic``), brushed around one of the object's principal axes (a turned part) or
    along it (a drawn one: the tangents along its meridians). Its change of the image,
    ``ModelBuffers.anisotropic_change`` (:mod:`invrender.render.anisotropic`), is
    integrated without Monte Carlo noise: against the difference of two path-traced renders
    (85 % noise at 32 spp) the correlation and the fitted weight were diluted sixfold."""

    name = "anisotropy"
    needs = "anisotropic"

    def _change(self, ctx: Context, i: int) -> np.ndarray:
        return ctx.cov * ctx.buf.anisotropic_change[i]

    @staticmethod
    def field(ctx, i: int) -> tuple[int, str]:
        """(axis, ``"around"`` or ``"along"``) of tangent field *i* of ``anisotropic_change``."""
        n_axes = len(ctx.buf.anisotropic_axes)
        return i % n_axes, "around" if i < n_axes else "along"

    def signature(self, ctx):
        """The partial correlation of the residual with the change, per tangent field,
        controlling for the model's object radiance and its specular part (what the
        extension's gain, or a highlight of another strength, would explain; the change
        itself is largest where the highlight is). The largest over the fields."""
        m = ctx.split.train_mask() & _interior(ctx)
        n_fields = len(ctx.buf.anisotropic_change)
        fields = [f"{how} axis {a}" for a, how in (self.field(ctx, i) for i in range(n_fields))]
        if not m.any():
            return Signature(0.0, False, {"partial_correlation_per_field": [0.0] * n_fields, "fields": fields})
        res = luminance(ctx.residual)[m]
        controls = np.stack([np.ones(len(res)), luminance(ctx.obj)[m], luminance(ctx.cov * ctx.buf.specular)[m]], -1)

        def beyond_controls(y):
            return y - controls @ np.linalg.lstsq(controls, y, rcond=None)[0]

        res_b = beyond_controls(res)
        raw, partial = [], []
        for i in range(n_fields):
            change = luminance(self._change(ctx, i))[m]
            raw.append(round(corr(res, change), 4))
            partial.append(round(corr(res_b, beyond_controls(change)), 4))
        c = float(max(partial))
        return Signature(c, c > ANISOTROPY_SUPPORT, {"partial_correlation_per_field": partial,
                                                     "correlation_per_field": raw, "fields": fields})

    def extend(self, ctx):
        """Object layer x per-channel gain + beta x the anisotropic change of one tangent
        field (around or along a principal axis), beta >= 0 shared by the channels; the
        field, the gains and beta by least absolute deviations on the training views, the
        field with the smallest training residual."""
        tm = ctx.split.train_mask() & (ctx.buf.coverage > 0)
        t = ctx.target_obj[tm]  # [n, 3]
        o = ctx.obj[tm]
        n = len(t)
        best = None
        for i in range(len(ctx.buf.anisotropic_change)):
            d = self._change(ctx, i)[tm]
            A = np.zeros((3 * n, 4))
            for c in range(3):
                A[c * n:(c + 1) * n, c] = o[:, c]
                A[c * n:(c + 1) * n, 3] = d[:, c]
            y = t.T.reshape(-1)
            coef = l1_lstsq(A, y, nonneg=(3,))
            e = float(np.abs(A @ coef - y).mean())
            if best is None or e < best[0]:
                best = (e, i, coef)
        _, i, coef = best
        gain, beta = coef[:3], float(coef[3])
        pred = ctx.image(ctx.obj * gain + beta * self._change(ctx, i))
        axis, brushed = self.field(ctx, i)
        return Extension(pred, {"axis_world": ctx.buf.anisotropic_axes[axis].round(4).tolist(), "brushed": brushed,
                                "weight": beta,
                                "probe_anisotropic": PROBE_ANISOTROPIC, "rgb_gain": gain.round(4).tolist()},
                         where=change_beyond_gain(ctx, pred, gain))


class Shadowing(Effect):
    name = "shadowing"

    def signature(self, ctx):
        m = ctx.split.train_mask() & _interior(ctx)
        if ctx.shadows_modelled:
            change = luminance(ctx.buf.radiance_unshadowed - ctx.buf.radiance)
        else:
            change = luminance(ctx.buf.radiance - ctx.buf.radiance_unshadowed)
        c = corr(luminance(ctx.residual)[m], change[m]) if m.any() else 0.0
        supported = (not ctx.shadows_modelled) and c > CORRELATION_SUPPORT
        return Signature(c, supported, {"already_modelled": ctx.shadows_modelled,
                                        "correlation_with_shadow_change": c})

    def extend(self, ctx):
        """The base model already traces shadow rays when ``shadows_modelled``; otherwise the
        extension is the shadowed radiance (visibility traced against the SDF)."""
        if ctx.shadows_modelled:
            return Extension(ctx.base, {"already_modelled": True})
        obj, g = refit_gain(ctx, ctx.cov * ctx.buf.radiance)
        return Extension(ctx.image(obj), {"rgb_gain": g.round(4).tolist()})


NEAR_BAKED_K = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
"""Intensities of a near light relative to the environment (times the median ratio of their
irradiances over the lit surface) that :meth:`NearLight.baked` scans."""
NEAR_BAKED_CORRELATION = 0.4
"""An absorbed near light is supported when the fitted albedo follows its gain at a partial
correlation above this by :data:`BAKED_SIGNIFICANCE` standard errors (and rises with it).
Measured on own fits (docs/benchmarks.md, round of the fourteenth session): `knot` near
light 1x 0.70 +- 0.03 and 0.5x 0.57 +- 0.04; clean `knot` 0.13 +- 0.05 (its light found 18
units away), clean `bowl` -0.61 (the albedo falls with it); over 16 positions 1.3 and 2
radii from the centre, clean `knot` -0.17 to +0.21 and clean `bowl` -0.35 to +0.25."""


class NearLight(Effect):
    """A point light near the object: the fitted BRDF lit from a position found by search,
    with inverse-square falloff and shadow rays against the SDF.

    Its diffuse and specular parts get their own non-negative intensity. Under one lighting
    a fit to the photos bakes most of a near light's diffuse irradiance into the albedo
    (rho' E_env = rho (E_env + E_near), the same in every view), and what it leaves is the
    light's highlights, which move with the viewpoint. The diffuse part's weight is then
    near 0 and the specular part's is the light's intensity; where the fit did not absorb
    the light (a fit to other captures of the object), both weights are the intensity."""

    name = "near_light"
    EXPLAINED = 0.03
    """The fitted point light must leave 3 % less training L1 residual than a plain gain."""

    def _shading(self, ctx, pos, m, shadows=False) -> tuple[np.ndarray, np.ndarray]:
        """Diffuse and specular radiance ``[N, 3]`` each from a unit-intensity point light at
        *pos* (normalised coordinates) at the pixels *m*: the fitted BRDF, inverse-square
        falloff."""
        import drjit as dr

        from ..appearance.brdf import BRDFParams, eval_terms
        from ..variant import jit

        ns = jit()
        b = ctx.buf
        x = b.p_norm[m]
        to_l = pos[None, :] - x
        d2 = (to_l**2).sum(-1)
        wo = to_l / np.sqrt(d2)[:, None]

        def a3(a):  # [N, 3] -> Array3f, N kept out of the kernels (nn.array3f)
            return array3f(a.T)

        p = BRDFParams(base_color=a3(b.albedo[m]), roughness=ns.Float(b.roughness[m].astype(np.float32)),
                       metallic=ns.Float(b.metallic[m].astype(np.float32)))
        with dr.suspend_grad():
            terms = eval_terms(p, a3(b.normal[m]), a3(-b.view_dir[m]), a3(wo))
            diffuse = np.array(terms.diffuse, np.float32).T / d2[:, None]
            specular = np.array(terms.specular, np.float32).T / d2[:, None]
        if shadows:
            lit = self._lit(ctx, pos)[m][:, None]
            diffuse, specular = diffuse * lit, specular * lit
        return diffuse, specular

    @staticmethod
    def _lit(ctx, pos) -> np.ndarray:
        """``[V, H, W]`` 1 where a point light at *pos* reaches the surface (a shadow ray
        against the SDF from every hit pixel, traced once per position and shared by the
        fit, the extension and the baked-albedo test), 0 in its shadow and off the object."""
        key = ("near_lit", *np.asarray(pos, float).round(6).tolist())
        if key not in ctx.cache:
            b = ctx.buf
            out = b.hit.astype(np.float32)
            if ctx.shadow_fn is not None:
                x = b.p_norm[b.hit]
                to_l = pos[None, :] - x
                dist = np.sqrt(np.maximum((to_l**2).sum(-1), 1e-6))  # a light on the surface: bounded
                out[b.hit] = ~ctx.shadow_fn(x + 0.01 * b.normal[b.hit], to_l / dist[:, None], dist)
            ctx.cache[key] = out
        return ctx.cache[key]

    @staticmethod
    def _mirror_ray_candidates(ctx, train: np.ndarray, top: float = 0.02) -> list[np.ndarray]:
        """Light positions (normalised coordinates) along the mirror rays of the pixels the
        model leaves darkest. A point light's highlights lie where the view ray, mirrored
        about the normal, points at the light, so the light lies along those rays x + t r:
        their least-squares meeting point (reweighted towards the rays that pass close) where
        it lies in front of the surfaces, and points along their mean direction from their
        mean origin. This starts the search where a coarse grid of positions would miss a
        narrow highlight. Empty where the residual has no bright interior pixels."""
        b = ctx.buf
        tm = train & b.hit & _interior(ctx)  # away from the silhouette, whose errors are the model's
        res = luminance(ctx.residual)[tm]
        n_top = max(20, int(top * len(res)))
        if len(res) < n_top:
            return []
        pick = np.argsort(res)[-n_top:]
        pick = pick[res[pick] > 0]
        if len(pick) < 3:
            return []
        x, n, v = b.p_norm[tm][pick], b.normal[tm][pick], b.view_dir[tm][pick]
        r = v - 2.0 * (v * n).sum(-1, keepdims=True) * n
        r /= np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-8)
        mean_r = r.mean(0)
        out = []
        if np.linalg.norm(mean_r) > 0.3:
            mean_r /= np.linalg.norm(mean_r)
            out += [x.mean(0) + t * mean_r for t in (0.5, 1.0, 1.6, 2.5, 4.0)]
        proj = np.eye(3)[None] - r[:, :, None] * r[:, None, :]  # [N, 3, 3] off-ray part
        w = np.ones(len(x))
        for _ in range(5):
            A = (w[:, None, None] * proj).sum(0)
            rhs = (w[:, None, None] * proj @ x[:, :, None]).sum(0)[:, 0]
            p = np.linalg.lstsq(A, rhs, rcond=None)[0]
            off = np.linalg.norm((proj @ (p - x)[:, :, None])[..., 0], axis=-1)
            w = 1.0 / np.maximum(off, 0.05)
        # rays from one convex highlight diverge from a point behind the surface: not the light
        if np.isfinite(p).all() and (((p - x) * r).sum(-1) > 0).mean() > 0.5 and np.linalg.norm(p) < 10.0:
            out.append(p)
        return out

    def _fit(self, ctx):
        from scipy.optimize import minimize

        from ..light.sg import fibonacci_sphere

        if "near" in ctx.cache:
            return ctx.cache["near"]
        b = ctx.buf
        tm = ctx.split.train_mask() & b.hit
        idx = np.flatnonzero(tm.reshape(-1))
        sub = np.random.default_rng(0).choice(idx, min(len(idx), 30000), replace=False)
        ms = np.zeros(tm.size, bool)
        ms[sub] = True
        ms = ms.reshape(tm.shape)
        obj, t = ctx.obj[ms], ctx.target_obj[ms]
        cov = b.coverage[ms][:, None]

        def solve(pos, shadows=False):
            s_diffuse, s_specular = (cov * s for s in self._shading(ctx, pos, ms, shadows))
            coef = np.zeros((3, 3))  # per channel: gain, diffuse weight, specular weight
            err = 0.0
            for c in range(3):
                A = np.stack([obj[:, c], s_diffuse[:, c], s_specular[:, c]], -1)
                coef[c] = l1_lstsq(A, t[:, c], iters=4, nonneg=(1, 2))
                err += float(np.abs(A @ coef[c] - t[:, c]).mean())
            return err, coef

        cands = [r * d for r in (1.3, 1.8, 2.6, 4.0) for d in fibonacci_sphere(48)]
        cands += self._mirror_ray_candidates(ctx, ctx.split.train_mask())
        scored = sorted(((solve(c)[0], i) for i, c in enumerate(cands)))
        best = None
        for _, i in scored[:3]:
            res = minimize(lambda p: solve(p)[0], cands[i], method="Nelder-Mead",
                           options={"maxfev": 60, "xatol": 1e-3, "fatol": 1e-9})
            if best is None or res.fun < best[0]:
                best = (res.fun, res.x)
        pos = best[1]
        e_light, coef = solve(pos, shadows=True)
        g = channel_gain(obj, t)
        e_gain = sum(float(np.abs(g[c] * obj[:, c] - t[:, c]).mean()) for c in range(3))
        ctx.cache["near"] = (pos, coef, 1.0 - e_light / max(e_gain, 1e-12))
        return ctx.cache["near"]

    def _irradiance(self, ctx, pos) -> np.ndarray:
        """``[V, H, W]`` the irradiance a unit point light at *pos* gives the surface at the hit
        pixels (cosine over squared distance, shadow rays against the SDF), 0 elsewhere."""
        key = ("near_irradiance", *np.asarray(pos, float).round(6).tolist())
        if key not in ctx.cache:
            b = ctx.buf
            x = b.p_norm[b.hit]
            to_l = pos[None, :] - x
            d2 = np.maximum((to_l**2).sum(-1), 1e-6)  # a light on the surface: bounded, not inf
            wl = to_l / np.sqrt(d2)[:, None]
            e = np.maximum((b.normal[b.hit] * wl).sum(-1), 0.0) / d2 * self._lit(ctx, pos)[b.hit]
            out = np.zeros(b.hit.shape, np.float32)
            out[b.hit] = e
            ctx.cache[key] = out
        return ctx.cache[key]

    def baked(self, ctx, pos) -> dict:
        """Whether the fitted albedo follows the light at *pos* (found from the residual's
        highlights, not from the albedo), beyond what a distant light explains.

        Under one lighting a fit bakes a near light's diffuse irradiance into the albedo,
        log rho' = log rho + log(1 + k E_near / E_env), k the light's intensity relative to
        the environment. So within each material the fitted albedo follows that gain, with the
        model's own shadowed irradiance log E_env and the normal's degree-2 spherical
        harmonics held fixed (:func:`baked_gain_slope` with controls): those are what an
        error of the fitted distant light (or of its visibility) leaves in an albedo, while
        the near light's inverse-square falloff and its own shadows are not a function of
        the normal. k is not known (the fit took it into the albedo), so the gain is scanned
        over :data:`NEAR_BAKED_K` times the median ratio and the scale whose gain the albedo
        follows most closely is kept; the statistic is the partial correlation, which a
        scale changes little (where the slope is 1 at the light's own k, the correlation is
        how much flatter the albedo is with the light divided out)."""
        b = ctx.buf
        alb = luminance(b.albedo)
        e_env = luminance(b.diffuse) / np.maximum(alb, 1e-3)
        m = ctx.split.train_mask() & _interior(ctx) & b.hit & (alb > 0.02) & (e_env > 1e-3)
        ratio = self._irradiance(ctx, pos) / np.maximum(e_env, 1e-3)
        lit = m & (ratio > 0)
        if lit.sum() < 100:
            return {"correlation": 0.0, "correlation_se": None, "slope": 0.0, "slope_se": None, "cells": 0}
        ratio = ratio / float(np.median(ratio[lit]))
        sh = _direction_basis(b.normal.reshape(-1, 3), 2)[:, 1:].reshape(*b.hit.shape, 8)  # the constant: the material means
        controls = np.concatenate([np.log(np.maximum(e_env, 1e-3))[..., None], sh], -1)
        best = None
        for k in NEAR_BAKED_K:
            r = baked_gain_slope(ctx, np.log1p(k * ratio), m, controls)
            if best is None or abs(r["correlation"]) > abs(best["correlation"]):
                best = {**r, "relative_intensity": float(k)}
        return best

    def absorbed_evidence(self, ctx, pos) -> tuple[dict, dict]:
        """(:attr:`Signature.absorbed` evidence, the :meth:`baked` statistics) for a light at *pos*."""
        baked = self.baked(ctx, pos)
        c, se = baked["correlation"], baked["correlation_se"]
        absorbed = {"supported": se is not None and baked["slope"] > 0 and c > NEAR_BAKED_CORRELATION + BAKED_SIGNIFICANCE * se,
                    "statistic": "albedo_follows_near_light_gain", "value": c, "se": se, "bar": NEAR_BAKED_CORRELATION,
                    "reason": (f"absorbed by the fit: no effect closes the held-out gap, but the residual's highlights "
                               f"place a point light {np.linalg.norm(pos):.2f} units from the centre, and within "
                               f"each material the fitted albedo follows that light's irradiance over the "
                               f"environment's, log(1 + k E_near / E_env), at partial correlation {c:.2f} +- "
                               f"{se or 0.0:.2f} beyond what a distant light explains: the fit took the near "
                               f"light's diffuse part for surface colour")}
        return absorbed, baked

    def signature(self, ctx):
        pos, coef, explained = self._fit(ctx)
        absorbed, baked = self.absorbed_evidence(ctx, pos)
        return Signature(float(explained), explained > self.EXPLAINED,
                         {"explained_beyond_gain": float(explained), "distance_from_centre": float(np.linalg.norm(pos)),
                          "albedo_follows_near_light_gain": baked}, absorbed=absorbed)

    def extend(self, ctx):
        pos, coef, _ = self._fit(ctx)
        b = ctx.buf
        s_diffuse, s_specular = np.zeros_like(ctx.obj), np.zeros_like(ctx.obj)
        s_diffuse[b.hit], s_specular[b.hit] = self._shading(ctx, pos, b.hit, shadows=True)
        pred = ctx.image(ctx.obj * coef[:, 0] + ctx.cov * (s_diffuse * coef[:, 1] + s_specular * coef[:, 2]))
        return Extension(pred, {"position_norm": pos.round(4).tolist(),
                                "intensity_rgb": coef[:, 2].round(5).tolist(),
                                "diffuse_intensity_rgb": coef[:, 1].round(5).tolist(),
                                "rgb_gain": coef[:, 0].round(4).tolist()},
                         where=change_beyond_gain(ctx, pred, coef[:, 0]),
                         absorbed_where=np.maximum(luminance(ctx.cov * (s_diffuse + s_specular)), 0.0))


LIBRARY: dict[str, Effect] = {e.name: e for e in [
    Interreflection(), Shadowing(), Exposure(), WhiteBalance(), ToneCurve(), Vignetting(), Defocus(), Noise(),
    Subsurface(), Anisotropy(), NearLight(), PoseError()]}
assert list(LIBRARY) == EFFECT_NAMES
