"""The noise floor (nominal, quantisation and measured noise) and the `noise` effect."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..where import NoiseModel, fit_noise, quantisation_variance
from .base import Context, Effect, Extension, Signature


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
        from ..where import immerkaer_highpass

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
