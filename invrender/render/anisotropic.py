"""How much brushed anisotropy would change the fitted model's highlights, without Monte
Carlo noise: the specular lobe of the BRDF (:mod:`invrender.appearance.brdf`), isotropic
and anisotropic, integrated against the SG light by one fixed quadrature per point.

The fitted model's specular lobe has a closed form under SG light only while it is
isotropic. The diagnosis needs the *change* anisotropy makes, ``S_aniso - S_iso``, which is
a few percent of the highlight: two path-traced renders, each with its own Monte Carlo
noise, bury it (at 32 samples per pixel the difference of two renders of the same scene
was 85 % noise, and a least-squares weight fitted against it shrank sixfold). Here both
lobes are integrated over the *same* directions with the same weights, so the difference
carries no sampling noise at all, only a smooth quadrature error that both share.

Per point the directions are reflections of half-vectors drawn from an isotropic GGX of
the widest alpha in play (``alpha_u`` of the anisotropic lobe) by a fixed 2-D Fibonacci
lattice, the same for every point, so the estimate varies smoothly over the image. Each
direction is weighted by ``1 / (S pdf)`` and lit by ``sum_k V_k G_k(w)``, the light's lobes
times the point's per-lobe visibility, the shadowing the SG shading uses
(:func:`invrender.render.sg_shading.shade_sg`). ``tests/test_anisotropic.py`` compares it
with Monte Carlo integration of the same integrand.
"""

from __future__ import annotations

import math

import numpy as np

from ..appearance.brdf import BRDFParams, eval_terms, ggx_alphas, ggx_d
from ..light.sg import SGLight
from ..variant import jit

GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def fibonacci_lattice(n: int) -> np.ndarray:
    """``[n, 2]`` points of the unit square: ``((i + 0.5) / n, frac(i phi))``."""
    i = np.arange(n, dtype=np.float64)
    return np.stack([(i + 0.5) / n, np.mod(i * GOLDEN, 1.0)], -1).astype(np.float32)


def _frame(normal):
    """An orthonormal ``(s, t)`` perpendicular to unit ``normal`` (Duff et al. 2017)."""
    import drjit as dr

    ns = jit()
    sign = dr.select(normal.z >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + normal.z)
    b = normal.x * normal.y * a
    s = ns.Array3f(1.0 + sign * normal.x * normal.x * a, sign * b, -sign * normal.x)
    t = ns.Array3f(b, sign + normal.y * normal.y * a, -normal.y)
    return s, t


def azimuthal_tangent(x, normal, axis: np.ndarray, centre: np.ndarray):
    """Unit tangent ``Array3f [N]`` running around *axis* through *centre* (brushed along the
    azimuth, Mitsuba's ``dp/du`` of cylindrical UVs), projected into each point's tangent
    plane; an arbitrary tangent where that direction is undefined (on the axis)."""
    import drjit as dr

    ns = jit()
    a = ns.Array3f(*map(float, np.asarray(axis, np.float64) / np.linalg.norm(axis)))
    c = ns.Array3f(*map(float, centre))
    t = dr.cross(a, x - c)
    t = t - dr.dot(t, normal) * normal
    length = dr.norm(t)
    fallback, _ = _frame(normal)
    return dr.select(length > 1e-6, t / dr.maximum(length, 1e-12), fallback)


def meridional_tangent(x, normal, axis: np.ndarray, centre: np.ndarray):
    """:func:`azimuthal_tangent` turned a quarter turn in each point's tangent plane: along
    the meridians of *axis* (brushed along it, as a drawn rod or wire, rather than around it,
    as a turned part; Mitsuba's ``dp/du`` of cylindrical UVs with u the height)."""
    import drjit as dr

    t = azimuthal_tangent(x, normal, axis, centre)
    return dr.normalize(dr.cross(normal, t))


def specular_quadrature(light: SGLight, p: BRDFParams, normal, view, tangents: list, anisotropic: float,
                        specular: float = 0.5, visibility=None, n_samples: int = 256,
                        chunk: int = 8192) -> tuple[np.ndarray, list[np.ndarray]]:
    """Specular radiance towards ``view`` (unit, surface to viewer) at ``N`` points with
    ``normal`` and BRDF ``p`` under ``light`` (``K`` lobes, optional per-point per-lobe
    ``visibility`` ``Float [N * K]``): the isotropic lobe ``[N, 3]`` and, for each tangent
    field of *tangents* (``Array3f [N]`` each), the lobe with principled's ``anisotropic``
    weight ``[N, 3]``, all integrated over the same ``n_samples`` directions per point."""
    import drjit as dr

    ns = jit()
    n_pts = dr.width(normal)
    k = light.count
    lattice = fibonacci_lattice(n_samples)
    u1, u2 = ns.Float(lattice[:, 0]), ns.Float(lattice[:, 1])
    iso = np.zeros((n_pts, 3), np.float32)
    aniso = [np.zeros((n_pts, 3), np.float32) for _ in tangents]
    for s0 in range(0, n_pts, chunk):
        m = min(chunk, n_pts - s0)
        elem = dr.arange(ns.UInt32, m * n_samples)
        pt_local = elem // n_samples
        pt = pt_local + s0
        smp = elem % n_samples
        n = dr.gather(ns.Array3f, normal, pt)
        v = dr.gather(ns.Array3f, view, pt)
        q = BRDFParams(dr.gather(ns.Array3f, p.base_color, pt), dr.gather(ns.Float, p.roughness, pt),
                       dr.gather(ns.Float, p.metallic, pt))
        # half-vectors from an isotropic GGX as wide as the anisotropic lobe's wide axis
        a_s, _ = ggx_alphas(q.roughness, anisotropic)
        w1, w2 = dr.gather(ns.Float, u1, smp), dr.gather(ns.Float, u2, smp)
        tan2 = a_s * a_s * w1 / dr.maximum(1.0 - w1, 1e-7)
        cos_t = dr.rsqrt(1.0 + tan2)
        sin_t = dr.safe_sqrt(1.0 - cos_t * cos_t)
        phi = 2.0 * math.pi * w2
        fs, ft = _frame(n)
        h = fs * (sin_t * dr.cos(phi)) + ft * (sin_t * dr.sin(phi)) + n * cos_t
        cos_vh = dr.dot(v, h)
        wo = 2.0 * cos_vh * h - v
        pdf_h = ggx_d(cos_t, a_s) * cos_t
        weight = dr.select((cos_vh > 0.0) & (dr.dot(wo, n) > 0.0),
                           4.0 * cos_vh / dr.maximum(pdf_h, 1e-12) / n_samples, 0.0)
        # sum_k V_k G_k(wo) in a symbolic loop over the lobes (unrolled, 128 lobes took a
        # minute to compile)
        def lobe_sum(j, radiance):
            g = dr.gather(ns.Array3f, light.amplitude, j) * dr.exp(
                dr.gather(ns.Float, light.sharpness, j) * (dr.dot(wo, dr.gather(ns.Array3f, light.axis, j)) - 1.0))
            if visibility is not None:
                g = g * dr.gather(ns.Float, visibility, pt * k + j)
            return j + 1, radiance + g

        _, radiance = dr.while_loop((dr.zeros(ns.UInt32, m * n_samples), dr.zeros(ns.Array3f, m * n_samples)),
                                    lambda j, radiance: j < k, lobe_sum)
        lit = radiance * weight
        dr.eval(lit, wo, n, v, q.base_color, q.roughness, q.metallic)  # shared by every lobe below

        def integrate(tangent):
            t = None if tangent is None else dr.gather(ns.Array3f, tangent, pt)
            f = eval_terms(q, n, v, wo, specular, t, anisotropic if t is not None else 0.0).specular
            val = lit * f
            out = np.stack([np.array(dr.block_sum(val[c], n_samples), np.float32) for c in range(3)], -1)
            return out

        iso[s0:s0 + m] = integrate(None)
        for i, tangent in enumerate(tangents):
            aniso[i][s0:s0 + m] = integrate(tangent)
    return iso, aniso


__all__ = ["azimuthal_tangent", "fibonacci_lattice", "meridional_tangent", "specular_quadrature"]
