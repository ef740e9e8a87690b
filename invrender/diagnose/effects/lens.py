"""Defocus: a depth-dependent (thin-lens) blur of the model's image."""

from __future__ import annotations

import numpy as np

from ..where import luminance
from .base import CORRELATION_SUPPORT, Effect, Extension, Signature, change_beyond_gain, corr, refit_gain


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
        from ..where import silhouette_distance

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
