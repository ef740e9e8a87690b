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
  direction (sharpness divided by ``4 n.v``) and multiplied with each light lobe in closed
  form, integrated over the upper hemisphere (tabulated). Two ways to weight it
  (:data:`SPECULAR_MODELS`):

  - ``sg_product`` (the default; PhySG's): Fresnel, Smith masking and ``1 / (4 cos_i)``
    taken at each product lobe's axis.
  - ``split_sum``: the warped lobe only *averages* the light (the product's
    integral over the lobe's own), and the lobe's energy is the exact directional albedo
    ``int f_s cos`` of the BRDF at ``(roughness, n.v)``, tabulated once by quadrature of
    :func:`invrender.appearance.brdf.eval_terms` (:func:`specular_albedo_tables`): the
    split-sum approximation of real-time rendering (Karis 2013), exact under a constant
    light. An isotropic warp of a wide or grazing lobe loses energy; on the fitted `bowl`'s
    pixels the ``sg_product`` form gave 81 % of a quadrature's specular, 48 % below
    ``n.v = 0.2``, the split sum 97 % (docs/benchmarks.md). A fit with it recovers roughness
    better but, on the `bowl`, relit worse, so it is an option
    (``MaterialFitConfig.specular_model``).

Both are approximations; ``tests/test_sg.py`` measures them against Monte Carlo
integration of the exact BRDF under the same light. An optional per-point, per-lobe
visibility ``[N * K]`` in [0, 1] multiplies each lobe's contribution (shadows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..appearance.brdf import (BRDFParams, eta_from_specular, eval_terms, fresnel_dielectric, ggx_alpha, ggx_d,
                               schlick_weight, smith_g1)
from ..light.sg import SGLight, bilinear_lookup, hemisphere_tables, lookup_hemisphere_table
from ..variant import jit

SPECULAR_MODELS = ("sg_product", "split_sum")
"""How :func:`shade_sg` weights the specular lobe (the module's docstring)."""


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


ALBEDO_TABLE_SHAPE = (33, 33)
"""Entries of :func:`specular_albedo_tables` over roughness in [0, 1] and ``n.v`` in
[:data:`ALBEDO_COS_MIN`, 1]."""
ALBEDO_COS_MIN = 1e-3


@lru_cache(maxsize=4)
def specular_albedo_tables(specular: float = 0.5, n_samples: int = 16384) -> np.ndarray:
    """``[3, R, C]`` float32: the directional albedo ``int f_s(v, w) cos(n, w) dw`` of the
    specular lobe of :func:`invrender.appearance.brdf.eval_terms` for the viewer at ``n.v``,
    over roughness (rows) and ``n.v`` (columns, :data:`ALBEDO_TABLE_SHAPE`), with Fresnel
    replaced by (0) the dielectric's of *specular*, (1) one, (2) Schlick's weight
    ``(1 - v.h)^5``. Since the BRDF's Fresnel is ``(1 - m) F_d + m (b + (1 - b) w)``, any
    metallic ``m`` and base colour ``b`` combine them linearly. By importance sampling of
    GGX half-vectors on a fixed 2-D Fibonacci lattice (*n_samples* per entry; 16384 are
    within 0.5 % of 65536 from ``n.v`` = 0.03 up, 1 % at the first column; 0.5 s once)."""
    import drjit as dr

    from .anisotropic import fibonacci_lattice

    ns = jit()
    n_r, n_c = ALBEDO_TABLE_SHAPE
    rough = np.linspace(0.0, 1.0, n_r, dtype=np.float32)
    cos_v = np.linspace(ALBEDO_COS_MIN, 1.0, n_c, dtype=np.float32)
    lattice = fibonacci_lattice(n_samples)
    entry = dr.arange(ns.UInt32, n_r * n_c * n_samples)
    cell, smp = entry // n_samples, entry % n_samples
    r = dr.gather(ns.Float, ns.Float(rough), cell // n_c)
    c = dr.gather(ns.Float, ns.Float(cos_v), cell % n_c)
    u1 = dr.gather(ns.Float, ns.Float(lattice[:, 0]), smp)
    u2 = dr.gather(ns.Float, ns.Float(lattice[:, 1]), smp)
    alpha = ggx_alpha(r)
    cos_t = dr.rsqrt(1.0 + alpha * alpha * u1 / dr.maximum(1.0 - u1, 1e-7))
    sin_t = dr.safe_sqrt(1.0 - cos_t * cos_t)
    phi = 2.0 * math.pi * u2
    n = ns.Array3f(0.0, 0.0, 1.0)
    v = ns.Array3f(dr.safe_sqrt(1.0 - c * c), 0.0, c)
    h = ns.Array3f(sin_t * dr.cos(phi), sin_t * dr.sin(phi), cos_t)
    cos_vh = dr.dot(v, h)
    w = 2.0 * cos_vh * h - v
    pdf_w = ggx_d(cos_t, alpha) * cos_t / dr.maximum(4.0 * dr.abs(cos_vh), 1e-12)
    weight = dr.select((cos_vh > 0.0) & (w.z > 0.0), 1.0 / dr.maximum(pdf_w, 1e-12) / n_samples, 0.0)
    out = []
    for metallic, base in ((0.0, 0.0), (1.0, 1.0), (1.0, 0.0)):
        p = BRDFParams(ns.Array3f(base), r, ns.Float(metallic))
        f = eval_terms(p, n, v, w, specular).specular.x
        out.append(np.array(dr.block_sum(f * weight, n_samples), np.float32).reshape(n_r, n_c))
    return np.stack(out)


@lru_cache(maxsize=4)
def _albedo_table_arrays(specular: float):
    ns = jit()
    return tuple(ns.Float(t.ravel()) for t in specular_albedo_tables(specular))


def specular_albedo(p: BRDFParams, cos_v, specular: float = 0.5):
    """Directional albedo ``Array3f`` of the specular lobe at ``n.v = cos_v`` for BRDF ``p``
    (a lookup in :func:`specular_albedo_tables`, differentiable in roughness, metallic, base
    colour and ``cos_v``)."""
    import drjit as dr

    ns = jit()
    n_r, n_c = ALBEDO_TABLE_SHAPE
    fi = dr.clip(p.roughness, 0.0, 1.0) * (n_r - 1)
    fj = (dr.clip(cos_v, ALBEDO_COS_MIN, 1.0) - ALBEDO_COS_MIN) / (1.0 - ALBEDO_COS_MIN) * (n_c - 1)
    a_die, a_one, a_sch = (bilinear_lookup(t, ALBEDO_TABLE_SHAPE, fi, fj) for t in _albedo_table_arrays(float(specular)))
    return ns.Array3f((1.0 - p.metallic) * a_die) + p.metallic * (p.base_color * (a_one - a_sch) + a_sch)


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


def shade_sg(light: SGLight, p: BRDFParams, normal, view, specular: float = 0.5, visibility=None,
             specular_model: str = "sg_product") -> SGShading:
    """Outgoing radiance towards ``view`` (unit, pointing from the surface to the viewer) at
    points with ``normal`` and BRDF ``p`` (all ``[N]``) under ``light`` (``K`` lobes); the
    specular lobe weighted by *specular_model* (:data:`SPECULAR_MODELS`)."""
    import drjit as dr

    ns = jit()
    k = light.count
    per_lobe = shade_sg_lobes(light, p, normal, view, specular, visibility, specular_model)
    return SGShading(ns.Array3f(*[dr.block_sum(per_lobe.diffuse[c], k) for c in range(3)]),
                     ns.Array3f(*[dr.block_sum(per_lobe.specular[c], k) for c in range(3)]))


def shade_sg_lobes(light: SGLight, p: BRDFParams, normal, view, specular: float = 0.5, visibility=None,
                   specular_model: str = "sg_product", lobes_at=None) -> SGShading:
    """:func:`shade_sg` lobe by lobe: ``Array3f [N * K]`` (point-major, point ``i`` lobe ``k``
    at ``i * K + k``), the radiance each lobe of *light* reflects; their sum over the lobes
    is :func:`shade_sg`. The image is linear in the lobes' amplitudes, so this is the
    response of every pixel to each lobe (what a light refit with the rest fixed solves for).
    *lobes_at*: ``(axis Array3f [N * K], sharpness Float [N * K])`` per point and lobe in
    place of *light*'s own (a light that is not distant,
    :func:`invrender.light.sg.proxy_sphere_lobes`)."""
    import drjit as dr

    if specular_model not in SPECULAR_MODELS:
        raise ValueError(f"specular_model {specular_model!r}: choose from {', '.join(SPECULAR_MODELS)}")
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
    if lobes_at is None:
        axis = dr.gather(ns.Array3f, light.axis, lobe)
        sharp = dr.gather(ns.Float, light.sharpness, lobe)
    else:
        axis, sharp = lobes_at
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
    split_sum = specular_model == "split_sum"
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
        if split_sum:
            spec += prod
            continue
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
    if split_sum:
        # the light averaged over the warped lobe (its products over its own integral, which
        # depends on the point only), times the lobe's exact energy
        cos_v_pt = dr.maximum(dr.dot(normal, view), 1e-4)
        a2_pt = ggx_alpha(p.roughness) ** 2
        lobe_mass = dr.zeros(ns.Float, n_pts)
        for c_j, s_j in GGX_AS_SGS:
            lobe_mass += c_j / (math.pi * a2_pt) * hemisphere_integral(cos_v_pt, s_j / a2_pt / (4.0 * cos_v_pt))
        energy = specular_albedo(p, cos_v_pt, specular) / dr.maximum(lobe_mass, 1e-20)
        spec = spec * dr.gather(ns.Array3f, energy, pt)
    return SGShading(diffuse, spec)
