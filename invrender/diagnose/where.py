"""Where the gap lies: residual maps, the analysis domain and its held-out split, region
breakdowns and the noise floor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .buffers import ModelBuffers

BLOCK_PX = 8
"""Side of the checkerboard blocks that split a held-out view into fit and eval pixels."""


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of linear RGB ``[..., 3]``."""
    return rgb @ np.array([0.2126, 0.7152, 0.0722], np.float32)


@dataclass
class Split:
    """Which pixels fit an extension's parameters and which score it.

    Global parameters (a tone curve, a vignetting polynomial, a point light) are fitted on
    the run's training views and scored on its held-out views. Per-view parameters (gains,
    pose) of a held-out view are fitted on the view's *fit* checkerboard blocks and scored
    on its *eval* blocks, as NeRF-W scores appearance codes on the half of an image they
    were not optimised on. Every extension is scored on the same pixels: the eval blocks of
    the held-out views.

    On photos the run was not fitted to (``ModelBuffers.independent``) every view is held
    out of the run's fit, and the split holds them all: each extension is then fitted once on
    all views (its reported parameters and map) and scored by two-fold cross-fitting
    (:meth:`folds`): fitted on half of the views, scored on the eval blocks of the other
    half, and the other way round. That scores it on eight times the pixels of the run's 4
    held-out views out of 32, seen from all sides."""

    domain: np.ndarray
    """``[V, H, W]`` bool: the object and a margin around it (the only pixels the model predicts)."""
    fit_block: np.ndarray
    """``[H, W]`` bool: the checkerboard half used to fit per-view parameters of held-out views."""
    train: list[int]
    held: list[int]
    cross_fitted: bool = False
    """Every view is both fitted and scored, by the two-fold cross-fitting of :meth:`folds`."""

    def folds(self) -> list["Split"]:
        """The splits that score an extension: itself, or with :attr:`cross_fitted` two
        folds, each fitting on every other view (interleaved by position) and scoring the rest."""
        if not self.cross_fitted:
            return [self]
        views = sorted(set(self.train) | set(self.held))
        halves = [views[0::2], views[1::2]]
        return [Split(self.domain, self.fit_block, train=halves[1 - k], held=halves[k]) for k in range(2)]

    def fit_pixels(self, v: int) -> np.ndarray:
        return self.domain[v] & (self.fit_block if v in self.held else True)

    def eval_pixels(self, v: int) -> np.ndarray:
        return self.domain[v] & ~self.fit_block

    def eval_mask(self) -> np.ndarray:
        """``[V, H, W]``: eval pixels of the held-out views, False elsewhere."""
        out = np.zeros_like(self.domain)
        for v in self.held:
            out[v] = self.eval_pixels(v)
        return out

    def train_mask(self) -> np.ndarray:
        out = np.zeros_like(self.domain)
        for v in self.train:
            out[v] = self.domain[v]
        return out

    def fit_mask(self, views) -> np.ndarray:
        out = np.zeros_like(self.domain)
        for v in views:
            out[v] = self.fit_pixels(v)
        return out


def make_split(buf: ModelBuffers, margin_px: int = 3) -> Split:
    from scipy import ndimage

    obj = buf.mask | (buf.coverage > 0)
    domain = np.stack([ndimage.binary_dilation(m, iterations=margin_px) for m in obj])
    h, w = domain.shape[1:]
    yy, xx = np.mgrid[0:h, 0:w]
    fit_block = ((yy // BLOCK_PX + xx // BLOCK_PX) % 2) == 0
    if buf.independent and buf.n_views >= 4:
        views = list(range(buf.n_views))
        return Split(domain, fit_block, views, views, cross_fitted=True)
    held = list(buf.held) if buf.held else [buf.train[-1]]
    train = [v for v in buf.train if v not in held]
    return Split(domain, fit_block, train, held)


def abs_residual(photo: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """``[..., ]`` channel-mean absolute difference (linear)."""
    return np.abs(photo - pred).mean(-1)


RESIDUAL_MAP_SIGMA_PX = 1.5
"""Gaussian width of the local mean that turns the residual into the ``none`` verdict's
where-map (:func:`local_mean`): the per-pixel residual is mostly the photos' and the model's
own noise, independent from pixel to pixel, while an effect's change spans many pixels."""


def local_mean(x: np.ndarray, domain: np.ndarray, sigma_px: float = RESIDUAL_MAP_SIGMA_PX) -> np.ndarray:
    """``[V, H, W]`` Gaussian-weighted mean of *x* over the *domain* pixels about each pixel
    (normalised convolution: pixels outside the domain neither count nor dilute the edge);
    0 outside the domain."""
    from scipy import ndimage

    out = np.zeros(x.shape, np.float32)
    for v in range(len(x)):
        inside = domain[v].astype(np.float64)
        num = ndimage.gaussian_filter(np.where(domain[v], x[v], 0.0).astype(np.float64), sigma_px)
        den = ndimage.gaussian_filter(inside, sigma_px)
        out[v] = np.where(domain[v], num / np.maximum(den, 1e-12), 0.0)
    return out


def silhouette_distance(mask: np.ndarray) -> np.ndarray:
    """``[V, H, W]`` distance in pixels to the nearest mask edge (both sides)."""
    from scipy import ndimage

    out = np.zeros(mask.shape, np.float32)
    for v in range(len(mask)):
        inside = ndimage.distance_transform_edt(mask[v])
        outside = ndimage.distance_transform_edt(~mask[v])
        out[v] = np.where(mask[v], inside, outside)
    return out


def image_radius(h: int, w: int) -> np.ndarray:
    """``[H, W]`` distance from the image centre, 1 at the corners."""
    y = (np.arange(h) + 0.5 - h / 2) / (h / 2)
    x = (np.arange(w) + 0.5 - w / 2) / (w / 2)
    return np.sqrt((x[None, :] ** 2 + y[:, None] ** 2) / 2.0)


def kmeans_labels(feats: np.ndarray, k: int = 3, seed: int = 0) -> np.ndarray:
    """``[N]`` int: k-means cluster of the feature rows ``[N, F]`` (centres from a sample of
    20000 rows; all 0 when the features are one material, within 1e-3)."""
    from scipy.cluster.vq import kmeans2

    if len(feats) < k or float(feats.std(0).max()) < 1e-3:
        return np.zeros(len(feats), np.int64)
    import warnings

    rng = np.random.default_rng(seed)
    sample = feats[rng.choice(len(feats), min(len(feats), 20000), replace=False)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an empty cluster on near-uniform materials is harmless
        centres, _ = kmeans2(sample.astype(np.float64), k, seed=seed, minit="++")
    return ((feats[:, None, :] - centres[None]) ** 2).sum(-1).argmin(1)


def material_clusters(buf: ModelBuffers, k: int = 3, seed: int = 0) -> np.ndarray:
    """``[V, H, W]`` int: k-means cluster of the fitted albedo and roughness at hits (-1 elsewhere)."""
    feats = np.concatenate([buf.albedo, buf.roughness[..., None]], -1)[buf.hit]
    labels = -np.ones(buf.hit.shape, np.int64)
    if len(feats) < k:
        return labels
    labels[buf.hit] = kmeans_labels(feats, k, seed)
    return labels


def regions(buf: ModelBuffers, domain: np.ndarray) -> dict[str, np.ndarray]:
    """Named boolean masks ``[V, H, W]`` (within *domain*) of the region breakdown."""
    h, w = buf.photo.shape[1:3]
    hit = buf.hit & domain
    sil = silhouette_distance(buf.mask)
    n_dot_v = np.abs((buf.normal * buf.view_dir).sum(-1))
    lum = luminance(buf.radiance)
    spec_share = luminance(buf.specular) / np.maximum(lum, 1e-6)
    shadow = luminance(buf.radiance) / np.maximum(luminance(buf.radiance_unshadowed), 1e-6)
    rad = np.broadcast_to(image_radius(h, w), domain.shape)
    lum_hits = lum[hit]
    lo, hi = (np.quantile(lum_hits, [0.2, 0.8]) if lum_hits.size else (0.0, 0.0))
    out = {
        "silhouette_band": domain & (sil <= 2.0),
        "interior": hit & (sil > 2.0),
        # the rest of the analysed pixels: the background beyond the band, and holes in the model
        "off_object": domain & (sil > 2.0) & ~hit,
        "cavities": hit & (buf.ambient_occlusion < 0.6),
        "grazing": hit & (n_dot_v < 0.3),
        "highlights": hit & (spec_share > 0.3),
        "shadowed": hit & (shadow < 0.7),
        "lit": hit & (shadow >= 0.95),
        "image_outer": domain & (rad > 0.5),
        "image_centre": domain & (rad <= 0.5),
        "bright": hit & (lum >= hi),
        "dark": hit & (lum <= lo),
    }
    clusters = material_clusters(buf)
    for c in range(int(clusters.max()) + 1):
        out[f"material_{c}"] = hit & (clusters == c)
    return out


def breakdown(err: np.ndarray, domain: np.ndarray, masks: dict[str, np.ndarray]) -> list[dict]:
    """Each region's share of the total residual against its share of pixels, ranked by
    the ratio of the two (how concentrated the gap is there); regions under 1 % of the
    pixels are ranked after the others (their ratio is noise)."""
    total = float(err[domain].sum())
    n = int(domain.sum())
    rows = []
    for name, m in masks.items():
        m = m & domain
        rows.append(_share_row(name, err[m], float(m.sum()) / max(n, 1), total))
    rows.sort(key=lambda r: (r["area_share"] < 0.01, -r["concentration"]))
    return rows


def _share_row(name: str, err_in: np.ndarray, area: float, total: float) -> dict:
    """A breakdown row: the residual values *err_in* of one part, whose share of the pixels is
    *area*, against the *total* residual."""
    share = float(err_in.sum()) / max(total, 1e-12)
    return {"name": name, "residual_share": share, "area_share": area,
            "concentration": share / area if area > 0 else 0.0,
            "mean_abs_residual": float(err_in.mean()) if err_in.size else 0.0}


def per_view_breakdown(err: np.ndarray, domain: np.ndarray, view_ids) -> list[dict]:
    """Each view's share of the total residual (*err* ``[V, H, W]`` inside *domain*) against
    its share of the pixels, ranked by their ratio, as :func:`breakdown`'s regions."""
    total, n = float(err[domain].sum()), int(domain.sum())
    rows = [{**_share_row(f"view_{int(vid):04d}", err[v][domain[v]], float(domain[v].sum()) / max(n, 1), total),
             "view_id": int(vid)} for v, vid in enumerate(view_ids)]
    rows.sort(key=lambda r: -r["concentration"])
    return rows


def per_channel_breakdown(photo, pred, domain) -> list[dict]:
    """Each colour channel's share of the total |photo - model| against its share of the
    values (a third each)."""
    d = np.abs(photo - pred)[domain]
    return [_share_row(f"channel_{c}", d[:, i], 1 / 3, float(d.sum())) for i, c in enumerate("RGB")]


IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
"""Immerkaer's (1996) noise-estimation kernel: zero response to locally planar signals;
``sum(K^2) = 36``."""


@dataclass
class NoiseProfile:
    """The white-noise variance of a residual per intensity bin (what :func:`fit_noise` fits)."""

    intensity: np.ndarray
    """``[bins]`` median linear radiance of each bin's pixels."""
    variance: np.ndarray
    """``[bins]`` white-noise variance in the bin (``4 (v1 - v2) / 3``, see :func:`fit_noise`)."""
    weight: np.ndarray
    """``[bins]`` pixel-channels in the bin."""
    pixel_variance: np.ndarray | None = None
    """``[bins]`` the high-pass variance at the pixel scale (``v1``: white noise and the
    residual's structure together); None in profiles made before it was recorded."""

    def measured_bins(self) -> int:
        """Bins whose white-noise variance is positive: where the residual's variance shrinks
        under 2 x 2 averaging as white noise does."""
        return int(((self.weight > 0) & np.isfinite(self.variance) & (self.variance > 0)).sum())

    def masked_by_structure(self) -> bool:
        """No bin's noise is measurable although the pixel-scale residual varies: its
        structure grows at least as much at the coarser scale as white noise shrinks, and
        hides whatever noise the photos have. A polished metal does this (the reflections the
        model blurs; ``scripts/noise_floor_check.py``), with Monte Carlo noise in its photos
        that a second render measures. Noise-free photos of a smooth residual look the same."""
        if self.measured_bins() > 0 or self.pixel_variance is None:
            return False
        v1 = self.pixel_variance[(self.weight > 0) & np.isfinite(self.pixel_variance)]
        return bool(v1.size and (v1 > 0).any())

    def log_slopes(self) -> tuple[float, float] | None:
        """Slopes of log variance against log intensity over the darker and the brighter half
        of the bins; None unless the noise is measurable (positive) in at least 6 bins.

        A linear sensor's noise variance ``read + shot x`` has a log-log slope that rises
        with x, from 0 (read noise) towards 1 (shot noise). Monte Carlo noise need not rise
        (a scene's dark pixels can be far less noisy than shot noise would make them), but
        it grows about linearly or faster at the bright end. A compressive response f turns
        the variance into ``f'(x)^2 var(x)``, whose slope falls by ``2 d log f' / d log x``
        where the curve bends: a slope that flattens at the bright end is the response, not
        the sensor (radiometric calibration from noise, Matsushita and Lin 2007)."""
        ok = (self.weight > 0) & np.isfinite(self.variance) & (self.variance > 0) & (self.intensity > 0)
        if ok.sum() < 6:
            return None
        lx, lv = np.log(self.intensity[ok]), np.log(self.variance[ok])
        n = len(lx) // 2
        lo = np.polyfit(lx[:n], lv[:n], 1)[0]
        hi = np.polyfit(lx[n:], lv[n:], 1)[0]
        return float(lo), float(hi)


@dataclass
class NoiseModel:
    """Heteroscedastic per-channel noise ``var(x) = read + shot * x`` of linear radiance x."""

    read: float
    shot: float
    n_pixels: int
    profile: NoiseProfile | None = None
    """The binned measurement the model was fitted to (None where too few pixels)."""

    def variance(self, x: np.ndarray) -> np.ndarray:
        return np.maximum(self.read + self.shot * np.maximum(x, 0.0), 0.0)

    def expected_abs(self, x: np.ndarray) -> np.ndarray:
        """E|n| of a zero-mean Gaussian with that variance."""
        return np.sqrt(2.0 / np.pi * self.variance(x))


FLOOR_STATUS = {
    "measured": "the pixel-scale white noise of the training residual, capped at a nominal capture's",
    "masked_by_structure": ("no noise measurable: in every intensity bin the residual's structure grows at "
                            "least as much under 2 x 2 averaging as white noise would shrink (detail the model blurs, "
                            "such as a polished metal's reflections, does this), so the floor holds no sensor "
                            "noise, only the 8-bit quantisation of LDR photos, and gap closed is a lower bound "
                            "(its denominator, L_base - L_floor, an upper bound)"),
    "not_measured": "too few training pixels to measure noise; the floor is 0 (8-bit quantisation only for LDR photos)",
}
"""What ``report.json`` ``noise.floor_status`` (and ``gap.floor_status``) can be, and what each means."""


def floor_status(nm: NoiseModel) -> str:
    """Which :data:`FLOOR_STATUS` the measured noise model *nm* is in."""
    prof = nm.profile
    if prof is None:
        return "not_measured"
    return "masked_by_structure" if prof.masked_by_structure() else "measured"


def immerkaer_highpass(residual: np.ndarray) -> np.ndarray:
    """``[V, H, W, C]`` Immerkaer's high-pass ``K * r`` of each view and channel, divided by 6
    (``sqrt(sum K^2)``): white noise of variance s^2 comes out with variance s^2."""
    from scipy import ndimage

    return np.stack([np.stack([ndimage.convolve(residual[v, ..., c], IMMERKAER, mode="nearest")
                               for c in range(residual.shape[-1])], -1) for v in range(len(residual))]) / 6.0


def _highpass_variance(residual: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per valid pixel and channel, Immerkaer's local noise-variance estimate ``(K * r)^2 / 36``."""
    return immerkaer_highpass(residual)[valid] ** 2


def _binned(x: np.ndarray, sq: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs, vs, ws = [], [], []
    for i in range(len(edges) - 1):
        sel = (x >= edges[i]) & (x <= edges[i + 1])
        if sel.sum() < 30:
            xs.append(np.nan), vs.append(np.nan), ws.append(0)
            continue
        xs.append(np.median(x[sel]))
        vs.append(np.median(sq[sel]) / 0.4549)
        ws.append(sel.sum())
    return np.array(xs), np.array(vs), np.array(ws, np.float64)


def fit_noise(residual: np.ndarray, intensity: np.ndarray, valid: np.ndarray, bins: int = 12) -> NoiseModel:
    """Fit :class:`NoiseModel` to the *white* part of *residual* (``[V, H, W, 3]``).

    Immerkaer's high-pass removes what is smooth at the pixel scale; a robust variance per
    intensity bin (median of squares / 0.455, the chi-square median) gives ``v1``. The same
    on the residual averaged over 2 x 2 blocks gives ``v2``. White noise of variance s^2
    gives ``v1 = s^2``, ``v2 = s^2 / 4``; structure the model misses (texture, reflections it
    cannot represent) does not shrink under the averaging, so with ``v1 = s^2 + S`` and
    ``v2 = s^2 / 4 + S``, ``s^2 = 4 (v1 - v2) / 3`` (structure that grows at the coarser scale
    only lowers the estimate). Then least squares of variance on intensity."""
    from scipy import ndimage

    ok = np.stack([ndimage.binary_erosion(m, iterations=2) for m in valid])
    sq1 = _highpass_variance(residual, ok).reshape(-1)
    x1 = intensity[ok].reshape(-1)
    if sq1.size < 100:
        return NoiseModel(0.0, 0.0, int(sq1.size))
    v, h, w = residual.shape[:3]
    h2, w2 = h // 2, w // 2

    def down(a):
        a = a[:, :2 * h2, :2 * w2]
        return a.reshape(v, h2, 2, w2, 2, *a.shape[3:]).mean((2, 4))

    ok2 = down(ok.astype(np.float32)) >= 1.0
    ok2 = np.stack([ndimage.binary_erosion(m, iterations=1) for m in ok2])
    sq2 = _highpass_variance(down(residual), ok2).reshape(-1)
    x2 = down(intensity)[ok2].reshape(-1)
    edges = np.quantile(x1, np.linspace(0, 1, bins + 1))
    xs, v1, ws = _binned(x1, sq1, edges)
    _, v2, ws2 = _binned(x2, sq2, edges) if sq2.size >= 100 else (None, np.full(bins, np.nan), np.zeros(bins))
    white = np.where(ws2 > 0, np.maximum(4.0 * (v1 - v2) / 3.0, 0.0), v1)
    keep = (ws > 0) & np.isfinite(white)
    profile = NoiseProfile(xs, white, np.where(keep, ws, 0.0), pixel_variance=v1)
    if keep.sum() < 2:
        return NoiseModel(float(np.nanmean(white)) if keep.any() else 0.0, 0.0, int(sq1.size), profile)
    xs, white, ws = xs[keep], white[keep], ws[keep]
    A = np.stack([np.ones(len(xs)), xs], -1)
    W = np.sqrt(ws)
    coef, *_ = np.linalg.lstsq(A * W[:, None], white * W, rcond=None)
    read, shot = float(coef[0]), float(coef[1])
    if shot < 0:  # no intensity dependence: constant variance
        read, shot = float(np.average(white, weights=ws)), 0.0
    return NoiseModel(max(read, 0.0), shot, int(sq1.size), profile)


def quantisation_variance(x_linear: np.ndarray) -> np.ndarray:
    """Variance of 8-bit sRGB quantisation expressed in linear radiance at *x_linear*."""
    from ..data.image_io import linear_to_srgb, srgb_to_linear

    e = linear_to_srgb(np.clip(x_linear, 0.0, 1.0))
    step = srgb_to_linear(np.clip(e + 0.5 / 255, 0, 1)) - srgb_to_linear(np.clip(e - 0.5 / 255, 0, 1))
    return step**2 / 12.0
