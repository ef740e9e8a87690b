"""Camera effects: exposure, white balance, the camera's response (tone curve) and vignetting."""

from __future__ import annotations

import numpy as np

from ..where import image_radius, luminance
from .base import (
    Context, Effect, Extension, Signature, _direction_basis, _interior, _per_view_gains, change_beyond_gain,
    channel_gain, corr, l1_lstsq, view_direction_r2,
)
from .noise import measured_noise
from .baked import BAKED_SIGNIFICANCE, MaterialCells, _partial_slope, jackknife_se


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
                         noise=measured_noise(ctx) if shaped else None, absorbed_where=absorbed_where,
                         partly_absorbed=absorbed_where is not None)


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
    must darken where they are imaged further out (:meth:`relative_falloff`; against other
    captures, relative to the run's own photos, :meth:`paired_falloff`), at a t below
    -2. Measured (docs/benchmarks.md): own-fit `knot` vignetting 0.5x t = -30 and -37.6 (two
    fits), shared `statue` 1x -28, shared `bowl` 1x -2.3 and -4.0 (two clean fits), shared
    `bowl` 0.5x -0.31, which the gate loses (the clean `bowl` fits' bias, t = +4.4 to +5.8,
    takes it towards 0); clean captures +5.6 to +6.2 (`knot`), -0.6 (own-fit `statue`, whose
    image-space fall-off, 11.7 %, is its silhouette's error: the gate's reason)."""

    PAIRED_AGREEMENT = 2.0
    """Against the run's own photos (:meth:`paired_falloff`), the falloff the captures add
    within the surface points must also exceed :attr:`FALLOFF` at the object's edge, and the
    slope across all the points (the views' means alone taken out) must lie within this factor
    of it, with its sign: a lens darkens every point alike. Measured (docs/benchmarks.md,
    twenty-sixth session), pooled / within: vignetting 1x 0.99 (`bowl`) and 1.01 (`knot`);
    interreflection 0.44 and 7.1, defocus 0.26 (`bowl`), tone curve 3.1 and 7.4, near light
    8.4 and subsurface 8.5 (`knot`)."""

    @classmethod
    def _agrees(cls, pooled: float, within: float) -> bool:
        return within < 0 and within * cls.PAIRED_AGREEMENT <= pooled <= within / cls.PAIRED_AGREEMENT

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
            ctx.cache["vig_rel"] = self._relative_slope(ctx, ctx.obj, ctx.target_obj, pooled=False)
        return ctx.cache["vig_rel"]

    def paired_falloff(self, ctx) -> dict | None:
        """:meth:`relative_falloff` of the diagnosed photos against the run's own photos
        (``ctx.own``, same cameras) in place of the model: the log-ratio photo / own photo of
        each pixel. The model's error, which both captures share, cancels from it, and with it
        the bias it gives the unpaired slope: clean captures read t = +4.4 to +7.1 against the
        synthetic `bowl`'s fits, which took a vignetted capture's t to -1.32 there; against the
        own photos the same capture reads -106 (docs/benchmarks.md, twenty-sixth session). What
        remains is what these captures add: a lens falloff the own captures lack (or, with the
        sign turned, one they have and these lack). None for the run's own captures."""
        own = ctx.own_target_obj
        if own is None:
            return None
        if "vig_paired" not in ctx.cache:
            ctx.cache["vig_paired"] = self._relative_slope(ctx, own, ctx.target_obj)
        return ctx.cache["vig_paired"]

    @staticmethod
    def _relative_slope(ctx, ref: np.ndarray, photo: np.ndarray, pooled: bool = True) -> dict:
        """The surface-relative slope of log(*photo* / *ref*) on r^2 (:meth:`relative_falloff`);
        *ref* and *photo*: ``[V, H, W, 3]`` object layers. *pooled*: also the slope across the
        points (``pooled_slope_r2``, which only the paired gate reads; 0.0 when not computed)."""
        buf = ctx.buf
        v, h, w = buf.hit.shape
        m = ctx.split.train_mask() & _interior(ctx)
        x = luminance(ref)[m]
        y = luminance(photo)[m]
        ok = (x > 1e-3) & (y > 1e-3)
        none = {"slope_r2": 0.0, "t": 0.0, "pixels": 0, "pooled_slope_r2": 0.0}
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
        _, tile_k = np.unique(tile[keep], return_inverse=True)

        def slope(cols):  # the r^2 slope with the controls that vary, and its t
            X = np.stack([c for c, sd in zip(cols[1:], spread) if sd >= 1e-4], -1)
            inv = np.linalg.inv(X.T @ X)
            beta = inv @ (X.T @ cols[0])
            u = cols[0] - X @ beta
            score = np.stack([np.bincount(tile_k, X[:, j] * u) for j in range(X.shape[1])], -1)
            se = float(np.sqrt(max((inv @ (score.T @ score) @ inv)[0, 0], 1e-30)))
            return float(beta[0]), float(beta[0] / se)

        within, t = slope(cs)
        out = {"slope_r2": within, "t": t, "pixels": int(keep.sum()), "pooled_slope_r2": 0.0}
        if not pooled:
            return out
        # the same slope with the views' means alone taken out, across all the points: a lens
        # gives every point the same falloff, so this equals the slope within the points;
        # an effect of the surface (where the cavities, edges or bright parts are) does not
        n_view = np.bincount(view_k).astype(np.float64)
        out["pooled_slope_r2"], _ = slope([c[keep] - (np.bincount(view_k, c[keep]) / n_view)[view_k]
                                           for c in (lr, r2, ndv, ndv * ndv)])
        return out

    def signature(self, ctx):
        g, a, b, r2, rmax = self._fit(ctx)
        fall = float(abs(a * rmax**2 + b * rmax**4))
        # the surface-relative slope: does the same surface point darken where it is imaged
        # further out? A gate at t < -2 only (not measurable, as on a rig that images the
        # object at one place, it gates nothing): the clean captures' slopes are biased
        # upwards, +0.08 on `knot`, +0.81 on `bowl`, which took the shared `bowl` vignetting
        # 1x case's slope to t = -2.3 (docs/benchmarks.md, round of 2026-12-16), and a clean
        # fit's t to +4.4 to +7 there. Against other captures, the same slope of the photos
        # relative to the run's own photos (paired_falloff) decides instead: the model's error
        # cancels from it
        rel = self.relative_falloff(ctx)
        paired = self.paired_falloff(ctx)
        gate = paired if paired is not None and paired["pixels"] > 0 else rel
        on_surface = gate["pixels"] == 0 or gate["t"] < -self.RELATIVE_T
        if gate is paired:
            # the paired slope has none of the model's error in its noise, so effects of the
            # surface reach t < -2 too (scene effects on the synthetic `knot` and `bowl`: -3 to
            # -13); they fall short of a lens's falloff, or give it another slope across the points
            on_surface = (on_surface and -paired["slope_r2"] * rmax**2 > self.FALLOFF
                          and self._agrees(paired["pooled_slope_r2"], paired["slope_r2"]))
        stats = {"a_r2": float(a), "b_r4": float(b), "falloff_at_object_edge": fall,
                 "relative_slope_r2": rel["slope_r2"], "relative_slope_t": rel["t"],
                 "relative_falloff_at_object_edge": float(-rel["slope_r2"] * rmax**2),
                 "relative_pixels": rel["pixels"],
                 "gate": "paired" if gate is paired else "relative"}
        if paired is not None:
            stats.update({"paired_slope_r2": paired["slope_r2"], "paired_slope_t": paired["t"],
                          "paired_pooled_slope_r2": paired["pooled_slope_r2"],
                          "paired_falloff_at_object_edge": float(-paired["slope_r2"] * rmax**2),
                          "paired_pixels": paired["pixels"]})
        return Signature(fall, fall > self.FALLOFF and on_surface, stats)

    def extend(self, ctx):
        """The radial gain g (1 + a r^2 + b r^4) on the model's object. Its where-map is the
        fall-off alone, |model with it - model x g|: a lens's vignetting is 1 at the image
        centre, and g is the brightness the fit got wrong, most of all when it absorbed the
        mean fall-off into its albedo (own-fit `knot` 1x: g = 1.07; with g in it the map is 0
        where g (1 + a r^2 + b r^4) crosses 1, and its top 10 % meet the true effect's at IoU
        0.35, without it at 0.83; docs/benchmarks.md, thirty-second session)."""
        g, a, b, r2, _ = self._fit(ctx)
        gain = (1.0 + a * r2 + b * r2 * r2)[..., None] * g
        pred = ctx.image(ctx.obj * gain)
        return Extension(pred, {"rgb_gain": g.round(5).tolist(), "a_r2": float(a), "b_r4": float(b),
                                "model": "(1 + a r^2 + b r^4), r = 1 at the corners"},
                         where=change_beyond_gain(ctx, pred, g))
