"""Closed-form shading of the BRDF (:mod:`invrender.appearance.brdf`) under a spherical-
Gaussian environment light, after PhySG (Zhang et al. 2021) — written here from the
published formulas, in Dr.Jit, differentiable in the light, the material and the normal.

For a point with normal ``n`` seen from ``v`` and lobes ``G_k``:

- diffuse: ``sum_k (1 - metallic) base / pi * B(v, w_k) * E_k(n)``, with ``E_k`` the
  lobe's clamped-cosine integral (tabulated, see :mod:`invrender.light.sg`) and ``B``
  Burley's diffuse factor ``f_diff + f_retro`` taken at the lobe's mean direction above
  the horizon;
- specular: the GGX distribution as a sum of three SGs about ``n`` (PhySG uses one, of
  sharpness ``2 / alpha^2``; see :data:`GGX_AS_SGS`), each warped to the reflected
  direction (sharpness divided by ``4 n.v``), multiplied with each light lobe in closed form and integrated over the upper
  hemisphere (tabulated); Fresnel, Smith masking and ``1 / (4 cos_i)`` are taken at the
  product lobe's axis.

Both are approximations; ``tests/test_sg.py`` measures them against Monte Carlo
integration of the exact BRDF under the same light. An optional per-point, per-lobe
visibility ``[N * K]`` in [0, 1] multiplies each lobe's contribution (shadows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

from ..appearance.brdf import BRDFParams, eta_from_specular, fresnel_dielectric, ggx_alpha, schlick_weight, smith_g1
from ..light.sg import SGLight, hemisphere_tables, lookup_hemisphere_table
from ..variant import jit


@dataclass
class SGShading:
    """Reflected radiance towards the viewer, ``Array3f [N]`` each."""

    diffuse: object
    specular: object

    @property
    def total(self):
        return self.diffuse + self.specular


GGX_AS_SGS = ((0.69476, 4.2663), (0.26214, 1.12102), (0.01929, 0.18673))
"""GGX's ``D(h)`` as ``sum_j c_j / (pi alpha^2) exp(s_j / alpha^2 (n.h - 1))``, pairs
``(c_j, s_j)``: a least-squares fit (done once, for this file) of the small-angle shape
``1 / (1 + 2x)^2``, ``x = (1 - n.h) / alpha^2``, with the constraint that ``D`` stays
normalised; within 3.6 % for x < 5 (PhySG uses one lobe, c = 1, s = 2: 94 % off in the
tails)."""


@lru_cache(maxsize=1)
def _tables():
    ns = jit()
    cc, hemi = hemisphere_tables()
    return ns.Float(cc.ravel()), ns.Float(hemi.ravel())


def clamped_cosine_integral(cos_axis_n, sharpness):
    """``int exp(s (a . d - 1)) max(n . d, 0) dd`` for a unit-amplitude lobe, from ``a . n``
    and the sharpness ``s`` (tabulated ratio times the exact lobe integral)."""
    import drjit as dr

    ratio = lookup_hemisphere_table(_tables()[0], sharpness, cos_axis_n)
    return ratio * (2.0 * math.pi / sharpness * (1.0 - dr.exp(-2.0 * sharpness)))


def hemisphere_integral(cos_axis_n, sharpness):
    """``int_{n . d > 0} exp(s (a . d - 1)) dd`` for a unit-amplitude lobe."""
    import drjit as dr

    ratio = lookup_hemisphere_table(_tables()[1], sharpness, cos_axis_n)
    return ratio * (2.0 * math.pi / sharpness * (1.0 - dr.exp(-2.0 * sharpness)))


def shade_sg(light: SGLight, p: BRDFParams, normal, view, specular: float = 0.5, visibility=None) -> SGShading:
    """Outgoing radiance towards ``view`` (unit, pointing from the surface to the viewer) at
    points with ``normal`` and BRDF ``p`` (all ``[N]``) under ``light`` (``K`` lobes)."""
    import drjit as dr

    ns = jit()
    k = light.count
    n_pts = dr.width(normal)
    elem = dr.arange(ns.UInt32, n_pts * k)
    lobe, pt = elem % k, elem // k

    n = dr.gather(ns.Array3f, normal, pt)
    v = dr.gather(ns.Array3f, view, pt)
    base = dr.gather(ns.Array3f, p.base_color, pt)
    rough = dr.gather(ns.Float, p.roughness, pt)
    metal = dr.gather(ns.Float, p.metallic, pt)
    axis = dr.gather(ns.Array3f, light.axis, lobe)
    sharp = dr.gather(ns.Float, light.sharpness, lobe)
    amp = dr.gather(ns.Array3f, light.amplitude, lobe)

    cos_v = dr.maximum(dr.dot(n, v), 1e-4)
    # --- diffuse
    cos_an = dr.dot(axis, n)
    e_cos = clamped_cosine_integral(cos_an, sharp)
    irr = amp * e_cos
    # Burley's factor depends on the light direction: take it at the lobe's mean direction
    # above the horizon, whose cosine is (int G cos) / (int_H G)
    cos_eff = dr.clip(e_cos / dr.maximum(hemisphere_integral(cos_an, sharp), 1e-12), 1e-3, 1.0)
    tangent = axis - cos_an * n
    t_len = dr.norm(tangent)
    tangent = dr.select(t_len > 1e-6, tangent / dr.maximum(t_len, 1e-12), dr.normalize(v - dr.dot(v, n) * n + 1e-6))
    w_l = cos_eff * n + dr.safe_sqrt(1.0 - cos_eff * cos_eff) * tangent
    h_l = dr.normalize(v + w_l)
    f_i = schlick_weight(cos_v)
    f_o = schlick_weight(cos_eff)
    cos_d = dr.dot(h_l, w_l)
    r_r = 2.0 * rough * cos_d * cos_d
    burley = (1.0 - 0.5 * f_i) * (1.0 - 0.5 * f_o) + r_r * (f_o + f_i + f_o * f_i * (r_r - 1.0))
    diffuse = base * ((1.0 - metal) * burley / math.pi) * irr

    # --- specular: GGX as a sum of warped lobes, each times the light lobe
    alpha = ggx_alpha(rough)
    a2 = alpha * alpha
    d_axis = 2.0 * cos_v * n - v  # mirror direction
    eta = eta_from_specular(specular)
    spec = dr.zeros(ns.Array3f, n_pts * k)
    for c_j, s_j in GGX_AS_SGS:
        d_sharp = s_j / a2 / (4.0 * cos_v)
        d_amp = c_j / (math.pi * a2)
        vec = d_sharp * d_axis + sharp * axis
        s_m = dr.norm(vec)
        a_m = vec / dr.maximum(s_m, 1e-8)
        # integral of the product lobe over the upper hemisphere
        cos_mn = dr.dot(a_m, n)
        # s_m - d_sharp - sharp without cancellation (d_sharp reaches 1e8 for sharp
        # highlights at grazing angles, where the float32 difference loses every digit):
        # (d + s)^2 - |d a_d + s a|^2 = 2 d s (1 - a_d . a)
        expo = -2.0 * d_sharp * sharp * dr.maximum(1.0 - dr.dot(d_axis, axis), 0.0) / (d_sharp + sharp + s_m)
        prod = amp * (d_amp * dr.exp(expo) * hemisphere_integral(cos_mn, s_m))
        w_o = dr.normalize(a_m + dr.maximum(0.02 - cos_mn, 0.0) * n)  # its axis, lifted above the horizon
        cos_o = dr.dot(n, w_o)
        h = dr.normalize(v + w_o)
        cos_vh = dr.dot(v, h)
        F = ns.Array3f((1.0 - metal) * fresnel_dielectric(cos_vh, eta)) + metal * (base + (1.0 - base) * schlick_weight(cos_vh))
        G = smith_g1(cos_v, cos_vh, alpha) * smith_g1(cos_o, dr.dot(w_o, h), alpha)
        # f cos_o = F D G / (4 cos_i): the cosine cancels; D is the warped lobe integrated above
        spec += F * (G / (4.0 * cos_v)) * prod

    if visibility is not None:
        diffuse = diffuse * visibility
        spec = spec * visibility
    return SGShading(
        ns.Array3f(*[dr.block_sum(diffuse[c], k) for c in range(3)]),
        ns.Array3f(*[dr.block_sum(spec[c], k) for c in range(3)]),
    )
