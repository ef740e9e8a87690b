"""Spherical-Gaussian environment light: lobes, their closed-form algebra, and conversions
to and from equirectangular maps.

A lobe is ``G(d) = amplitude * exp(sharpness * (axis . d - 1))`` (world directions, +y up,
Mitsuba's envmap frame; see :mod:`invrender.light.envmap`). The closed forms used:

- integral over the sphere: ``2 pi amplitude / sharpness * (1 - exp(-2 sharpness))``;
- product of two lobes: a lobe with ``sharpness_m axis_m = s1 a1 + s2 a2`` and amplitude
  ``mu1 mu2 exp(sharpness_m - s1 - s2)``;
- the clamped-cosine integral ``int G(d) max(n . d, 0) dd`` and the hemisphere integral
  ``int_{n . d > 0} G(d) dd``: no elementary closed form, so both are tabulated once over
  (sharpness, axis . n) by a 1-D quadrature (:func:`hemisphere_tables`; < 0.5 % error, any
  sharpness) and looked up bilinearly and differentiably in shading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .envmap import equirect_directions, pixel_solid_angles


@dataclass(frozen=True)
class SGLobes:
    """K spherical-Gaussian lobes (numpy)."""

    axis: np.ndarray
    """Unit lobe axes ``[K, 3]`` (world, +y up)."""
    sharpness: np.ndarray
    """Lobe sharpness ``[K]`` (larger is narrower; the lobe's angular width is ~1/sqrt(sharpness) rad)."""
    amplitude: np.ndarray
    """Linear RGB radiance at the lobe axis ``[K, 3]``."""

    def __post_init__(self):
        k = len(self.axis)
        if self.axis.shape != (k, 3) or self.sharpness.shape != (k,) or self.amplitude.shape != (k, 3):
            raise ValueError(f"SGLobes: axis {self.axis.shape}, sharpness {self.sharpness.shape}, "
                             f"amplitude {self.amplitude.shape}; expected [K, 3], [K], [K, 3]")

    @property
    def count(self) -> int:
        return len(self.axis)

    def radiance(self, d: np.ndarray) -> np.ndarray:
        """Radiance in unit directions ``[..., 3]`` -> ``[..., 3]``."""
        cos = np.einsum("...c,kc->...k", d, self.axis)
        w = np.exp(self.sharpness * (cos - 1.0))
        return np.einsum("...k,kc->...c", w, self.amplitude)

    def integral(self) -> np.ndarray:
        """Each lobe's integral over the sphere, ``[K, 3]``."""
        s = self.sharpness[:, None]
        return 2.0 * np.pi * self.amplitude / s * (1.0 - np.exp(-2.0 * s))

    def rotated_y(self, degrees: float) -> "SGLobes":
        """The light turned by *degrees* about the world up axis (+y)."""
        a = math.radians(degrees)
        c, s = math.cos(a), math.sin(a)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        return SGLobes(self.axis @ R.T, self.sharpness.copy(), self.amplitude.copy())

    def to_array(self) -> np.ndarray:
        """``[K, 7]`` rows: axis (3), sharpness (1), amplitude (3) (PhySG's file layout)."""
        return np.concatenate([self.axis, self.sharpness[:, None], self.amplitude], 1).astype(np.float32)

    @staticmethod
    def from_array(a: np.ndarray, where: str = "SG array") -> "SGLobes":
        a = np.asarray(a, np.float64)
        if a.ndim != 2 or a.shape[1] != 7:
            raise ValueError(f"{where}: shape {a.shape}, expected [K, 7] (axis, sharpness, RGB amplitude)")
        axis = a[:, :3] / np.maximum(np.linalg.norm(a[:, :3], axis=1, keepdims=True), 1e-12)
        return SGLobes(axis, np.abs(a[:, 3]), a[:, 4:7])


_TABLE_LOG_SHARPNESS = (-4.0, 9.5, 96)  # natural log of sharpness: min, max, entries
_TABLE_COS = 129  # entries of axis . n over [-1, 1]


@lru_cache(maxsize=1)
def hemisphere_tables() -> tuple[np.ndarray, np.ndarray]:
    """Two tables over (log sharpness, cos) of a unit lobe's integrals restricted by a
    normal ``n`` at ``cos = axis . n``, each divided by the lobe's full integral:
    ``clamped_cosine[i, j] = int G max(n.d, 0) / int G`` and ``hemisphere[i, j] =
    int_{n.d > 0} G / int G``, ``[96, 129]`` float32. Computed by 1-D quadrature: about the
    lobe axis the azimuthal integral of ``max(n.d, 0)`` is closed form."""
    lo, hi, n_s = _TABLE_LOG_SHARPNESS
    sharp = np.exp(np.linspace(lo, hi, n_s))[:, None, None]  # [S, 1, 1]
    c = np.linspace(-1.0, 1.0, _TABLE_COS)[None, :, None]  # [1, C, 1]
    # u = s (1 - cos theta) in [0, 2 s]: G sin(theta) dtheta = exp(-u) du / s
    t = (np.arange(2048) + 0.5) / 2048  # [U]
    u_max = np.minimum(2.0 * sharp, 50.0)
    u = t[None, None, :] * u_max
    du = u_max / 2048
    cos_t = np.clip(1.0 - u / sharp, -1.0, 1.0)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t ** 2))
    sin_b = np.sqrt(np.maximum(0.0, 1.0 - c ** 2))
    A = c * cos_t  # n.d = A + B cos(phi)
    B = sin_b * sin_t
    ratio = np.clip(-A / np.maximum(B, 1e-12), -1.0, 1.0)
    phi0 = np.arccos(ratio)  # max(A + B cos phi, 0) > 0 for |phi| < phi0
    ring_cos = np.where(A >= B, 2 * np.pi * A, np.where(A <= -B, 0.0, 2.0 * (A * phi0 + B * np.sin(phi0))))
    ring_hemi = np.where(A >= B, 2 * np.pi, np.where(A <= -B, 0.0, 2.0 * phi0))
    w = np.exp(-u) * du / sharp
    total = 2.0 * np.pi / sharp[..., 0] * (1.0 - np.exp(-2.0 * sharp[..., 0]))
    cc = np.sum(w * ring_cos, -1) / total
    hemi = np.sum(w * ring_hemi, -1) / total
    return cc.astype(np.float32), np.clip(hemi, 0.0, 1.0).astype(np.float32)


def lookup_hemisphere_table(table, sharpness, cos_axis_n):
    """Bilinear, differentiable lookup of a :func:`hemisphere_tables` table (a Dr.Jit Float
    of the flattened table) at Dr.Jit ``sharpness`` and ``cos_axis_n`` arrays."""
    import drjit as dr

    lo, hi, n_s = _TABLE_LOG_SHARPNESS
    fs = (dr.clip(dr.log(sharpness), lo, hi) - lo) / (hi - lo) * (n_s - 1)
    fc = (dr.clip(cos_axis_n, -1.0, 1.0) + 1.0) * 0.5 * (_TABLE_COS - 1)
    return bilinear_lookup(table, (n_s, _TABLE_COS), fs, fc)


def bilinear_lookup(table, shape: tuple[int, int], fi, fj):
    """Bilinear, differentiable lookup of a row-major ``shape`` table (a Dr.Jit Float of the
    flattened table) at fractional Dr.Jit indices ``fi`` (rows) and ``fj`` (columns), each
    already clipped to ``[0, n - 1]``."""
    import drjit as dr

    from ..variant import jit

    ns = jit()
    n_i, n_j = shape
    i0 = dr.minimum(ns.UInt32(dr.floor(fi)), n_i - 2)
    j0 = dr.minimum(ns.UInt32(dr.floor(fj)), n_j - 2)
    wi = fi - ns.Float(i0)
    wj = fj - ns.Float(j0)
    base = i0 * n_j + j0
    t00 = dr.gather(ns.Float, table, base)
    t01 = dr.gather(ns.Float, table, base + 1)
    t10 = dr.gather(ns.Float, table, base + n_j)
    t11 = dr.gather(ns.Float, table, base + n_j + 1)
    return (1 - wi) * ((1 - wj) * t00 + wj * t01) + wi * ((1 - wj) * t10 + wj * t11)


class SGLight:
    """K lobes as Dr.Jit arrays, for shading (differentiable when the arrays are)."""

    def __init__(self, axis, sharpness, amplitude):
        self.axis = axis
        """Unit lobe axes, ``Array3f [K]``."""
        self.sharpness = sharpness
        """``Float [K]``."""
        self.amplitude = amplitude
        """Linear RGB, ``Array3f [K]``."""

    @property
    def count(self) -> int:
        import drjit as dr

        return dr.width(self.sharpness)

    @staticmethod
    def from_lobes(lobes: SGLobes) -> "SGLight":
        from ..variant import jit

        ns = jit()
        f32 = np.float32
        return SGLight(ns.Array3f(lobes.axis.T.astype(f32)), ns.Float(lobes.sharpness.astype(f32)),
                       ns.Array3f(lobes.amplitude.T.astype(f32)))

    def to_lobes(self) -> SGLobes:
        ax = np.array(self.axis, np.float64).T
        return SGLobes(ax / np.linalg.norm(ax, axis=1, keepdims=True), np.array(self.sharpness, np.float64),
                       np.array(self.amplitude, np.float64).T)


def proxy_sphere_lobes(light: SGLight, x, radius: float):
    """*light*'s lobes painted on a sphere of *radius* about the origin (a near-field room,
    each lobe's axis its direction from the centre), as seen from the points *x*
    ``Array3f [N]`` inside it: per (point, lobe) axis ``Array3f [N * K]`` and sharpness
    ``Float [N * K]``, point-major (point ``i`` lobe ``k`` at ``i * K + k``, the layout of
    :func:`invrender.render.sg_shading.shade_sg_lobes`). Seen from ``x`` the lobe lies
    along ``a' = (R a - x) / d``, ``d = |R a - x|``; its angular width scales by ``R / d``
    across the line of sight and by a further ``cos(a', a)`` along it (the patch is seen
    obliquely), so the sharpness becomes ``s (d / R)^2 / cos(a', a)``, the isotropic lobe
    of the same solid angle. Radiance is constant along a ray, so the amplitudes stay. As
    *radius* grows this tends to *light*; against ray tracing the sphere, within 8 % of a
    lobe's peak at ``R = 2`` and 2.5 % at ``R = 4`` for points within 0.9 of the centre
    (``tests/test_sg.py``)."""
    import drjit as dr

    from ..variant import jit

    ns = jit()
    if not radius > 0:
        raise ValueError(f"proxy sphere radius {radius}: must be positive")
    k = light.count
    n = dr.width(x)
    elem = dr.arange(ns.UInt32, n * k)
    lobe, pt = elem % k, elem // k
    a = dr.gather(ns.Array3f, light.axis, lobe)
    to_lobe = radius * a - dr.gather(ns.Array3f, x, pt)
    dist = dr.norm(to_lobe)
    axis = to_lobe / dr.maximum(dist, 1e-8)
    sharp = dr.gather(ns.Float, light.sharpness, lobe) * dr.square(dist / radius) / dr.maximum(dr.dot(axis, a), 1e-3)
    return axis, sharp


class TrainableSGLight:
    """SG lobes as raw, unconstrained Dr.Jit parameters (for Adam): interleaved axis
    ``[3K]`` (normalised when used), log sharpness ``[K]``, log amplitude ``[3K]``."""

    def __init__(self, lobes: SGLobes):
        from ..variant import jit

        ns = jit()
        f32 = np.float32
        self.count = lobes.count
        self.raw = {
            "axis": ns.Float(lobes.axis.astype(f32).reshape(-1)),
            "log_sharpness": ns.Float(np.log(np.maximum(lobes.sharpness, 1e-6)).astype(f32)),
            "log_amplitude": ns.Float(np.log(np.maximum(lobes.amplitude, 1e-8)).astype(f32).reshape(-1)),
        }

    def params(self) -> dict:
        return dict(self.raw)

    def load_params(self, p: dict) -> None:
        self.raw = {k: p[k] for k in self.raw}

    def light(self) -> SGLight:
        """The lobes as an :class:`SGLight` (differentiable in the raw parameters)."""
        import drjit as dr

        from ..variant import jit

        ns = jit()
        return SGLight(dr.normalize(_as_vec3(ns, self.raw["axis"])), dr.exp(self.raw["log_sharpness"]),
                       dr.exp(_as_vec3(ns, self.raw["log_amplitude"])))

    def lobes(self) -> SGLobes:
        p = {k: np.array(v, np.float64) for k, v in self.raw.items()}
        axis = p["axis"].reshape(-1, 3)
        return SGLobes(axis / np.linalg.norm(axis, axis=1, keepdims=True), np.exp(p["log_sharpness"]),
                       np.exp(p["log_amplitude"]).reshape(-1, 3))


def sg_product(axis1, sharp1, amp1, axis2, sharp2, amp2):
    """Product of two lobes (numpy, broadcasting): ``(axis, sharpness, amplitude)``."""
    v = sharp1[..., None] * axis1 + sharp2[..., None] * axis2
    sm = np.linalg.norm(v, axis=-1)
    am = v / np.maximum(sm[..., None], 1e-12)
    mu = amp1 * amp2 * np.exp(sm - sharp1 - sharp2)[..., None]
    return am, sm, mu


def fibonacci_sphere(k: int) -> np.ndarray:
    """``k`` near-uniform unit directions ``[k, 3]`` (golden-angle spiral, +y from 1 to -1)."""
    if k < 1:
        raise ValueError(f"need at least one lobe (got {k})")
    i = np.arange(k) + 0.5
    y = 1.0 - 2.0 * i / k
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], 1)


def initial_lobes(k: int = 128, radiance: float = 0.5, overlap: float = 2.0) -> SGLobes:
    """PhySG-style initial light: ``k`` lobes on a Fibonacci sphere, all alike, summing to
    roughly constant *radiance* (grey) in every direction. The sharpness makes neighbouring
    lobes overlap: the lobe width is *overlap* times the mean spacing between axes."""
    axis = fibonacci_sphere(k)
    spacing = math.sqrt(4.0 * math.pi / k)  # mean angular spacing (rad)
    sharpness = 1.0 / (overlap * spacing) ** 2
    one = 2.0 * math.pi / sharpness * (1.0 - math.exp(-2.0 * sharpness))
    amp = radiance * 4.0 * math.pi / (k * one)
    return SGLobes(axis, np.full(k, sharpness), np.full((k, 3), amp))


def lobes_to_envmap(lobes: SGLobes, height: int = 256, width: int = 512) -> np.ndarray:
    """Equirect map ``[H, W, 3]`` (float32, linear) of the lobes in Mitsuba's envmap
    convention, to drive its ``envmap`` emitter."""
    return lobes.radiance(equirect_directions(height, width)).astype(np.float32)


@dataclass
class SGFitConfig:
    """Fitting K lobes to an equirect map (``envmap_to_lobes``)."""

    lobes: int = 128
    """Number of lobes K."""
    iters: int = 1500
    """Adam steps."""
    lr: float = 0.05
    """Learning rate of the raw parameters."""
    height: int = 64
    """The map is area-downsampled to this height (width 2x) before fitting."""
    log_weight: float = 0.5
    """Weight of the log-radiance term beside the linear one (HDR maps: the sun dominates
    a linear fit; the log term keeps the sky)."""
    seed: int = 0
    """Seed of the axis jitter of the initialisation."""


def _overlap_weights(edges_in: np.ndarray, edges_out: np.ndarray) -> np.ndarray:
    """``[n_out, n_in]``: the share of input cell *i* (between ``edges_in[i]`` and
    ``edges_in[i + 1]``, increasing) that lies in output cell *j* (exact, any ratio)."""
    lo = np.maximum(edges_in[None, :-1], edges_out[:-1, None])
    hi = np.minimum(edges_in[None, 1:], edges_out[1:, None])
    return np.clip(hi - lo, 0.0, None) / np.maximum(np.diff(edges_in)[None, :], 1e-300)


def _row_edges(height: int) -> np.ndarray:
    """``[height + 1]`` -cos(polar angle) at the row edges of an equirect map whose first and
    last rows sit on the poles (:mod:`invrender.light.envmap`): increasing, and a row's share
    of solid angle is its share of this interval."""
    return -np.cos(np.clip((np.arange(height + 1) - 0.5) / (height - 1), 0, 1) * np.pi)


def _downsample_env(env: np.ndarray, height: int) -> np.ndarray:
    """Area-average an equirect map to ``[height, 2 height, 3]``, weighted by solid angle: each
    output texel is the mean radiance over the solid angle it covers, so the map's energy
    (radiance x solid angle) is kept wherever a small bright source falls."""
    H, W = env.shape[:2]
    if H <= height:
        return env.astype(np.float64)
    Ry = _overlap_weights(_row_edges(H), _row_edges(height))  # [h, H]
    Rx = _overlap_weights(np.arange(W + 1) / W, np.arange(2 * height + 1) / (2 * height))  # [w, W]
    w_sa = pixel_solid_angles(H, W)  # [H, W]
    energy = env * w_sa[..., None]  # [H, W, 3] radiance x solid angle
    num = np.einsum("xj,yjc->yxc", Rx, np.einsum("yi,ijc->yjc", Ry, energy))  # per output texel
    return num / pixel_solid_angles(height, 2 * height)[..., None]


def envmap_to_lobes(env: np.ndarray, cfg: SGFitConfig | None = None) -> tuple[SGLobes, dict]:
    """Fit K lobes to an equirect HDR map ``[H, W, 3]`` (Mitsuba convention) by minimising
    the solid-angle-weighted error in linear and log radiance. Returns the lobes and
    ``{"rel_l2": .., "log_rmse": .., "energy_ratio": ..}`` measured on the fitted grid."""
    import drjit as dr

    from ..nn import Adam
    from ..variant import jit

    cfg = cfg or SGFitConfig()
    if env.ndim != 3 or env.shape[2] < 3:
        raise ValueError(f"environment map: shape {env.shape}, expected [H, W, 3]")
    ns = jit()
    target = np.maximum(_downsample_env(np.asarray(env[..., :3], np.float64), cfg.height), 0.0)
    h, w = target.shape[:2]
    dirs = equirect_directions(h, w).reshape(-1, 3)
    sa = pixel_solid_angles(h, w).reshape(-1)
    n_px, k = len(sa), cfg.lobes
    init = initial_lobes(k, radiance=1.0)
    rng = np.random.default_rng(cfg.seed)
    axis0 = init.axis + 0.01 * rng.normal(size=init.axis.shape)
    # each lobe starts at the map's radiance at its axis, scaled for the lobes' overlap
    at_axis = target.reshape(-1, 3)[np.argmax(dirs @ axis0.T, axis=0)]
    amp0 = np.maximum(at_axis, 1e-4) * init.amplitude[0, 0]
    trainable = TrainableSGLight(SGLobes(axis0 / np.linalg.norm(axis0, axis=1, keepdims=True),
                                         init.sharpness, amp0))
    opt = Adam(trainable.params(), lr=cfg.lr)
    # one element per (pixel, lobe), summed over lobes with block_sum
    elem = dr.arange(ns.UInt32, n_px * k)
    lobe, pix = elem % k, elem // k
    d = dr.gather(ns.Array3f, ns.Array3f(dirs.T.astype(np.float32)), pix)
    t = ns.Array3f(target.reshape(-1, 3).T.astype(np.float32))
    wgt = ns.Float((sa / sa.sum()).astype(np.float32))
    log_t = dr.log(t + 1e-3)
    scale = float(np.sum(target.reshape(-1, 3) ** 2 * (sa / sa.sum())[:, None])) + 1e-12

    for _ in range(cfg.iters):
        trainable.load_params(opt.params)
        lt = trainable.light()
        a = dr.gather(ns.Array3f, lt.axis, lobe)
        sharp = dr.gather(ns.Float, lt.sharpness, lobe)
        amp = dr.gather(ns.Array3f, lt.amplitude, lobe)
        contrib = amp * dr.exp(sharp * (dr.dot(a, d) - 1.0))
        L = ns.Array3f(*[dr.block_sum(contrib[c], k) for c in range(3)])
        lin = dr.sum(wgt * dr.squared_norm(L - t)) / scale
        lg = dr.sum(wgt * dr.squared_norm(dr.log(dr.maximum(L, 0.0) + 1e-3) - log_t))
        dr.backward(lin + cfg.log_weight * lg)
        opt.step()
    trainable.load_params(opt.params)
    lobes = trainable.lobes()
    return lobes, envmap_fit_error(lobes, target)


def _as_vec3(ns, flat):
    """Interleaved ``[3 K]`` Float -> Array3f ``[K]`` (differentiable gathers)."""
    import drjit as dr

    k = dr.width(flat) // 3
    i = dr.arange(ns.UInt32, k) * 3
    return ns.Array3f(dr.gather(ns.Float, flat, i), dr.gather(ns.Float, flat, i + 1), dr.gather(ns.Float, flat, i + 2))


def envmap_fit_error(lobes: SGLobes, env: np.ndarray) -> dict:
    """How well *lobes* reproduce an equirect map ``[H, W, 3]`` (solid-angle weighted):
    relative L2 error of the radiance, RMS error of log(1e-3 + radiance), and the ratio of
    total energies (lobes / map)."""
    h, w = env.shape[:2]
    sa = pixel_solid_angles(h, w)[..., None]
    pred = lobes.radiance(equirect_directions(h, w))
    env = np.asarray(env[..., :3], np.float64)
    rel = math.sqrt(float(np.sum(sa * (pred - env) ** 2) / np.sum(sa * env ** 2)))
    log_rmse = math.sqrt(float(np.sum(sa * (np.log(1e-3 + np.maximum(pred, 0)) - np.log(1e-3 + np.maximum(env, 0))) ** 2)
                               / (3 * np.sum(sa))))
    return {"rel_l2": rel, "log_rmse": log_rmse, "energy_ratio": float(np.sum(sa * pred) / np.sum(sa * env))}


REFERENCE_AXIS_MAPS = {
    # our (x, y, z) from the file's axis columns: (column index, sign) each; measured by
    # trying all 48 signed permutations against the map each fit came with
    # (scripts/bench_sg.py): the best one is 2.6x (PhySG) / 4x (InvRender) better than the next
    "physg": ((2, 1.0), (1, 1.0), (0, -1.0)),
    "invrender": ((1, 1.0), (2, 1.0), (0, 1.0)),
}


def load_reference_fit(path, convention: str | None = None) -> SGLobes:
    """Read an SG fit saved by PhySG or InvRender (``[K, 7]`` ``.npy``: axis, sharpness,
    amplitude, with ``abs`` taken of sharpness and amplitude as both codes do) into our
    frame. *convention* ``physg`` / ``invrender``; by default taken from the file name."""
    from pathlib import Path

    path = Path(path)
    name = convention or next((c for c in REFERENCE_AXIS_MAPS if path.name.lower().startswith(c)), None)
    if name not in REFERENCE_AXIS_MAPS:
        raise ValueError(f"{path}: unknown SG convention {name!r}; pass convention= one of {sorted(REFERENCE_AXIS_MAPS)}")
    raw = np.load(path).astype(np.float64)
    if raw.ndim != 2 or raw.shape[1] != 7:
        raise ValueError(f"{path}: shape {raw.shape}, expected [K, 7]")
    out = raw.copy()
    for dst, (src, sign) in enumerate(REFERENCE_AXIS_MAPS[name]):
        out[:, dst] = sign * raw[:, src]
    out[:, 4:] = np.abs(out[:, 4:])
    return SGLobes.from_array(out, str(path))
