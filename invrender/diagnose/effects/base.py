"""Shared parts of the effect library: the analysis context, what a signature and an extension
return, robust fits and correlations, and the viewpoint test."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..buffers import ModelBuffers
from ..where import NoiseModel, Split, luminance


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
    own: ModelBuffers | None = None
    """The same model renders against the run's own captures (its photos, masks and background
    plate), when the diagnosed captures are other ones taken with the same cameras; None for the
    run's own captures. Statistics that the model's own error biases read the diagnosed photos
    against these (:meth:`Vignetting.paired_falloff`)."""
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

    def _object_layer(self, buf: ModelBuffers) -> np.ndarray:
        """*buf*'s photos less the background the model's coverage leaves uncovered."""
        return buf.photo - (1.0 - self.cov) * buf.background

    @property
    def target_obj(self) -> np.ndarray:
        """What the object layer should be: photo - (1 - coverage) x background."""
        return self._object_layer(self.buf)

    @property
    def own_target_obj(self) -> np.ndarray | None:
        """:attr:`target_obj` of the run's own captures (:attr:`own`), or None."""
        return None if self.own is None else self._object_layer(self.own)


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
    expected |extra noise|, for an effect that adds light or blurs the image the change
    beyond the extension's own scale refit, for ``pose_error`` the photo's own change under
    the camera correction (:meth:`PoseError.photo_change`); None: the diagnosis maps the
    whole change the extension makes to the image (camera effects, whose scale is part of
    the effect)."""
    where_source: str | None = None
    """How :attr:`where` was made, in words (the report's ``where.map_source``); None: the
    diagnosis says it from the kind of map."""
    absorbed_where: np.ndarray | None = None
    """``[V, H, W]`` where the effect lies when the fit absorbed it (:attr:`Signature.absorbed`):
    the change the model predicts for it (the indirect or near light; a response curve's
    change of the radiance), which the fitted parameters already reproduce, so the
    extension's change of the image does not show it."""
    partly_absorbed: bool = False
    """The extension measured that the fit absorbed part of the effect, and
    :attr:`absorbed_where` is the change that part makes (the tone curve whose contrast slope
    the fitted albedo shows). The extension's prediction then holds only what the fit left,
    so the diagnosis maps the two changes together, whatever the verdict's kind."""


def _irls_l1(A: np.ndarray, y: np.ndarray, iters: int, weighted_solve: Callable,
             x0: np.ndarray | None = None) -> np.ndarray:
    """``argmin sum |A x - y|`` by iteratively reweighted least squares: *weighted_solve*
    ``(A, y, w) -> x`` minimises ``sum w (A x - y)^2`` under the caller's constraints.

    Started from least squares (no *x0*) it returns the last iterate. Given *x0* (a feasible
    start, whose residual sets the first weights) it returns the iterate of lowest L1
    objective, *x0* among them: never worse than *x0*, however few the reweightings. From a
    start far from the answer (the least-squares solution, pulled by a column with a few
    very large values) IRLS converges slowly, and its last iterate can be worse than a
    simpler model nested in it."""
    A = np.asarray(A, np.float64)
    y = np.asarray(y, np.float64)
    if len(y) == 0:
        return np.zeros(A.shape[1])
    eps = 1e-4 * max(float(np.abs(y).mean()), 1e-8)
    best = None  # (x, its L1), tracked from a given start only
    if x0 is None:  # from least squares: the last iterate
        x, w = np.zeros(A.shape[1]), np.ones(len(y))
    else:
        x = np.asarray(x0, np.float64)
        r = np.abs(A @ x - y)
        w, best = 1.0 / np.maximum(r, eps), (x, float(r.sum()))
    for _ in range(iters):
        x = weighted_solve(A, y, w)
        r = np.abs(A @ x - y)
        w = 1.0 / np.maximum(r, eps)
        if best is not None and float(r.sum()) < best[1]:
            best = (x, float(r.sum()))
    return x if best is None else best[0]


def l1_gain(x: np.ndarray, y: np.ndarray) -> float:
    """The exact ``argmin_g sum |g x - y|`` over ``[N]`` samples: ``sum |x_i| |g - y_i / x_i|``
    is minimised by the median of the ratios ``y_i / x_i`` weighted by ``|x_i|`` (samples
    with x_i = 0 add a constant). Samples where x or y is not finite are left out. 0 where
    every x_i is 0. (:func:`l1_lstsq` uses it for a single column: 8 reweightings left
    the L1 up to 1.5 % above this one's.)"""
    x = np.asarray(x, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(-1)
    at = (x != 0) & np.isfinite(x) & np.isfinite(y)
    if not at.any():
        return 0.0
    ratio, w = y[at] / x[at], np.abs(x[at])
    order = np.argsort(ratio)
    cum = np.cumsum(w[order])
    return float(ratio[order][np.searchsorted(cum, 0.5 * cum[-1])])


GRAM_RCOND = 1e-13
"""Relative cut of the singular values of the normal equations in :func:`l1_lstsq`'s
reweighted solves, after each weighted column is scaled to unit norm (so a column's size
does not matter, only its independence): 1e-13 of the largest squared singular value, i.e.
the scaled columns' singular values below about 3e-7 of the largest, a column the others
reproduce to that precision (a float64 Gram matrix holds about 1e-16 of it)."""


def l1_lstsq(A: np.ndarray, y: np.ndarray, iters: int = 8, nonneg: tuple[int, ...] = (),
             x0: np.ndarray | None = None) -> np.ndarray:
    """Least absolute deviations ``argmin_x sum |A x - y|`` by iteratively reweighted least
    squares: the fits minimise the residual the diagnosis scores (L1), so a few badly
    modelled highlights do not drag a gain. Columns in *nonneg* are clipped at 0: the most
    negative of them is set to 0 and the rest refitted, until none is negative. With *x0*
    (feasible) the result is never worse than it (:func:`_irls_l1`). A single column is
    solved exactly (:func:`l1_gain`, clipped at 0 when it is in *nonneg*), without
    reweighting."""
    A = np.asarray(A)
    if A.ndim == 2 and A.shape[1] == 1 and len(y):  # convex in one variable: clipped at 0 if held there
        g = l1_gain(A[:, 0], y)
        return np.array([max(g, 0.0) if 0 in nonneg else g])

    def solve(A, y, w):
        # the weighted problem through its (columns x columns) normal equations: the same
        # minimiser as the tall weighted problem, at a fraction of its cost (the near light
        # solves thousands of these); a cut of the Gram matrix's small singular values
        # (the squares of the tall matrix's) leaves degenerate columns at the least norm
        # (of the unit-norm columns' weights)
        Aw = A * w[:, None]
        gram, rhs = Aw.T @ A, Aw.T @ y
        d = np.sqrt(np.diag(gram))  # each weighted column's norm: solved in unit-norm columns
        d[d == 0] = 1.0
        gram, rhs = gram / np.outer(d, d), rhs / d
        free = list(range(A.shape[1]))
        while True:
            x = np.zeros(A.shape[1])
            if free:
                x[free] = np.linalg.lstsq(gram[np.ix_(free, free)], rhs[free], rcond=GRAM_RCOND)[0] / d[free]
            negative = [j for j in nonneg if j in free and x[j] < 0]
            if not negative:
                return x
            free.remove(min(negative, key=lambda j: x[j]))

    return _irls_l1(A, y, iters, solve, x0)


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
    """Per-channel L1 gain of y ~ g x over ``[N, 3]`` samples (exact: :func:`l1_gain`)."""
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
    where-map of an effect that adds light or blurs the image, so that a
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
