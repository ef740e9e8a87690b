"""Light-transport and material effects: subsurface scattering, interreflection, anisotropy,
shadowing and a near light."""

from __future__ import annotations

import numpy as np

from ..buffers import PROBE_ANISOTROPIC, ModelBuffers
from ...nn import array3f
from ..where import luminance
from .base import (
    CORRELATION_SUPPORT, Context, Effect, Extension, Signature, _direction_basis, _interior,
    change_beyond_gain, channel_gain, corr, l1_lstsq, l1_nnls, light_outside_silhouette, refit_gain,
)
from .baked import BAKED_SIGNIFICANCE, BAKED_SLOPE, baked_gain_slope
from .camera import Exposure, follows_viewpoint
from .lens import _blur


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

    LAYERS = ("surface", "diffused", "medium", "through", "behind", "specular")
    """The extension's layers, each weighted per channel (``>= 0``): ``surface`` D, the
    model's diffuse part; ``diffused`` G_sigma * D, the light that enters and leaves with the
    surface's colour; ``medium`` G_sigma * E, light diffused deep enough to take the medium's
    colour instead of the surface texture (E = D / (albedo (1 - metallic)), the diffuse
    shading); ``through`` E(-n), light that entered the far side of a thin part; ``behind``
    E(d), with d the view direction, the light behind the object as the camera looks through
    it, which brightens the whole object in the views that face a bright part of the sky (the
    full-mode `knot` subsurface capture's per-view gains follow its mean at r = 0.84; it takes the
    held-out gap closed from 0.06 to 0.22 there, docs/benchmarks.md, thirty-fifth session);
    ``specular`` S, the boundary's reflection, kept sharp."""

    def _fit(self, ctx):
        """(sigma, weights ``[3, 6]`` per channel and layer, object layer ``[pixels, 3]``):
        the diffusion extension, computed once (see :meth:`extend`)."""
        if "sss_fit" in ctx.cache:
            return ctx.cache["sss_fit"]
        rows = np.flatnonzero((ctx.split.train_mask() & (ctx.buf.coverage > 0)).reshape(-1))
        sub = rows[::3]
        t = ctx.target_obj.reshape(-1, 3)
        shading = diffuse_shading(ctx.buf)
        fixed = {"surface": (ctx.cov * ctx.buf.diffuse).reshape(-1, 3),
                 "through": (ctx.cov * back_shading(ctx, shading)).reshape(-1, 3),
                 "behind": (ctx.cov * behind_shading(ctx, shading)).reshape(-1, 3),
                 "specular": (ctx.cov * ctx.buf.specular).reshape(-1, 3)}

        def layers(sigma, at=slice(None)):
            """``[6, pixels, 3]`` the layers at diffusion radius *sigma* (px), at pixels *at*."""
            return np.stack([fixed["surface"][at], self._blurred_diffuse(ctx, sigma)[at],
                             (ctx.cov * self._smooth_layer(ctx, shading, sigma, "shading")).reshape(-1, 3)[at],
                             fixed["through"][at], fixed["behind"][at], fixed["specular"][at]])

        def solve(L, at):
            """``[3, 6]`` per-channel non-negative L1 weights of layers *L* (taken at *at*)."""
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
        of the opposite normal) or from behind the object along the view (the shading of the
        view direction), and the reflection at the boundary stays sharp. sigma by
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


def shading_towards(ctx: Context, shading: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``[V, H, W, 3]`` the diffuse shading of :func:`shading_sh` evaluated at *direction*
    (``[V, H, W, 3]``, unit) in place of each pixel's normal (0 off the object)."""
    coef = shading_sh(ctx, shading)
    e = np.maximum(_direction_basis(direction.reshape(-1, 3), 2) @ coef, 0.0).reshape(shading.shape)
    return np.where(ctx.buf.hit[..., None], e, 0.0)


def behind_shading(ctx: Context, shading: np.ndarray) -> np.ndarray:
    """``[V, H, W, 3]`` the diffuse shading of the view direction, E(d) with d the direction
    from the camera to the point (:func:`shading_towards`): the light from behind the object
    as the camera looks through it."""
    return shading_towards(ctx, shading, ctx.buf.view_dir)


def back_shading(ctx: Context, shading: np.ndarray) -> np.ndarray:
    """``[V, H, W, 3]`` the diffuse shading of the opposite normal, E(-n)
    (:func:`shading_towards`): the light that falls on the far side of the surface."""
    return shading_towards(ctx, shading, -ctx.buf.normal)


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


SEARCH_IRLS_ITERS = 4
"""Reweightings of the near light's intensity fit at each trial position of its search (a
ranking of positions), from each of two starts, the better kept: least squares, which a
few very large highlight values pull far off (alone, it placed the polished-metal
capture's near light 2.8 from the truth, where the fit was no better than the plain gain),
and the plain gain, which converges slowly where the light is strong (its
weights start at 0: on the absorbed-near-light test's photos its L1 at the true position
was 7 % above the least-squares start's). docs/benchmarks.md, twenty-fourth session."""
FINAL_IRLS_ITERS = 32
"""Reweightings at the position found, whose L1 is the signature. On residuals with a few
very large values (a polished metal's highlights) the fit from the least-squares start is
6 % above its optimum after 4 reweightings, worse than the plain gain; from the gain it is
within 1e-6 after 4 and 1e-8 after 16 (a synthetic problem against the exact optimum:
``test_l1_fits_reach_the_lp_optimum_and_never_lose_to_their_start``); 32 leave margin for
real residuals at the cost of milliseconds."""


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

        from ...appearance.brdf import BRDFParams, eval_terms
        from ...variant import jit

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

        from ...light.sg import fibonacci_sphere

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

        # the plain gain, exact: what the light must do better than. A gain left short of its
        # optimum would count as light what the light's own gain column converges further
        g = channel_gain(obj, t)
        e_gain = sum(float(np.abs(g[c] * obj[:, c] - t[:, c]).mean()) for c in range(3))

        def solve(pos, shadows=False, final=False):
            s_diffuse, s_specular = (cov * s for s in self._shading(ctx, pos, ms, shadows))
            coef = np.zeros((3, 3))  # per channel: gain, diffuse weight, specular weight
            err = 0.0
            for c in range(3):
                A = np.stack([obj[:, c], s_diffuse[:, c], s_specular[:, c]], -1)

                def l1_of(x):
                    return float(np.abs(A @ x - t[:, c]).sum())

                # two starts, the better kept: from least squares (slow where a few very
                # large highlight values pull it) and from the plain gain (slow where the
                # light is strong: its weights start at 0)
                x = min((l1_lstsq(A, t[:, c], iters=SEARCH_IRLS_ITERS, nonneg=(1, 2), x0=x0)
                         for x0 in (None, np.array([g[c], 0.0, 0.0]))), key=l1_of)
                if final:  # converged from there: never worse than it, so than the gain
                    x = l1_lstsq(A, t[:, c], iters=FINAL_IRLS_ITERS, nonneg=(1, 2), x0=x)
                coef[c] = x
                err += l1_of(x) / len(t)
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
        e_light, coef = solve(pos, shadows=True, final=True)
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
