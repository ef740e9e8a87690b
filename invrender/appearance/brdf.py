"""The one BRDF of invrender: Mitsuba's ``principled`` BSDF restricted to reflection
(no sheen, clearcoat, transmission or spec tint), written in Dr.Jit so it is
differentiable and runs wherever the renderer runs. The fitted model is isotropic; the
``anisotropic`` option (with a tangent field) exists for the diagnosis, which asks how much
brushed anisotropy would change the image.

With ``wi`` towards the viewer and ``wo`` towards the light (Mitsuba's naming: ``wi`` is the
direction the path arrived from), ``h = normalize(wi + wo)``, ``alpha = max(1e-3, roughness^2)``:

    f(wi, wo) cos(theta_o) = (1 - metallic) * base_color / pi * (f_diff + f_retro) * cos(theta_o)
                           + F(wi . h) * D(h) * G(wi, wo) / (4 cos(theta_i))

- ``f_diff = (1 - F_i / 2)(1 - F_o / 2)``, ``f_retro = R_r (F_o + F_i + F_o F_i (R_r - 1))`` with
  ``F_x = (1 - cos theta_x)^5`` and ``R_r = 2 roughness (h . wo)^2``: Burley's (Disney) diffuse
  with retro-reflection, which Mitsuba's principled BSDF uses. With ``roughness -> 0`` and
  near-normal angles it is Lambert; the difference is a grazing-angle term.
- ``D``: GGX (Trowbridge-Reitz); ``G``: the separable Smith masking-shadowing for GGX.
  Anisotropic (principled's ``anisotropic`` = ``a`` in [0, 1]): ``aspect = sqrt(1 - 0.9 a)``,
  ``alpha_u = max(1e-3, roughness^2 / aspect)`` along the tangent, ``alpha_v = max(1e-3,
  roughness^2 aspect)`` along the bitangent, ``D`` and the Smith ``G1`` with the alpha
  projected on each direction's azimuth (Heitz 2014).
- ``F = (1 - metallic) F_dielectric(eta) + metallic * Schlick(F0 = base_color)``, where
  ``F_dielectric`` is the exact unpolarised Fresnel reflectance of a dielectric with
  ``eta = 2 / (1 - sqrt(0.08 specular)) - 1`` (``specular = 0.5`` -> ``eta = 1.5``, F0 = 4 %).

``tests/test_brdf.py`` compares :func:`eval_cos` with Mitsuba's own ``principled`` BSDF at
random directions and parameters. Everything that shades (the SG closed forms, the Monte
Carlo references, the synthetic captures' material) uses this definition, so a synthetic
capture is exactly representable by the fitted model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..variant import jit

ALPHA_MIN = 1e-3
"""Smallest GGX alpha (Mitsuba's principled BSDF clamps ``roughness^2`` to it)."""


@dataclass
class BRDFParams:
    """Per-point BRDF parameters (Dr.Jit arrays of one width ``N``)."""

    base_color: object
    """Linear RGB base colour in [0, 1], ``Array3f [N]`` (albedo of the diffuse lobe; F0 of metals)."""
    roughness: object
    """Perceptual roughness in [0, 1], ``Float [N]``; GGX alpha = roughness^2."""
    metallic: object
    """Metallic weight in [0, 1], ``Float [N]``."""


def eta_from_specular(specular: float) -> float:
    """Mitsuba principled's ``specular`` -> relative index of refraction."""
    if not 0.0 <= specular < 12.5:
        raise ValueError(f"specular {specular}: must lie in [0, 12.5) (0.5 is a 4 % dielectric)")
    return 2.0 / (1.0 - math.sqrt(0.08 * specular)) - 1.0


def schlick_weight(cos):
    """``(1 - cos)^5``, with cos clamped to [0, 1]."""
    import drjit as dr

    m = dr.clip(1.0 - cos, 0.0, 1.0)
    m2 = m * m
    return m2 * m2 * m


def fresnel_dielectric(cos_i, eta: float):
    """Unpolarised Fresnel reflectance of a dielectric interface (``cos_i >= 0`` from the
    side of relative index ``eta``), 1 under total internal reflection."""
    import drjit as dr

    cos_i = dr.abs(cos_i)
    eta_ti = 1.0 / eta
    cos_t2 = 1.0 - eta_ti * eta_ti * (1.0 - cos_i * cos_i)
    cos_t = dr.safe_sqrt(cos_t2)
    a_s = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    a_p = (cos_t - eta * cos_i) / (cos_t + eta * cos_i)
    return dr.select(cos_t2 <= 0.0, 1.0, 0.5 * (a_s * a_s + a_p * a_p))


def ggx_d(cos_h, alpha):
    """GGX normal distribution ``D(h)`` at ``cos_h = n . h`` (0 below the horizon)."""
    import drjit as dr

    a2 = alpha * alpha
    c2 = cos_h * cos_h
    denom = c2 * (a2 - 1.0) + 1.0
    return dr.select(cos_h > 0.0, a2 / (math.pi * denom * denom), 0.0)


def smith_g1(cos_v, cos_vh, alpha):
    """Smith masking of GGX for a direction with ``cos_v = n . v`` and ``cos_vh = v . h``."""
    import drjit as dr

    c2 = dr.maximum(cos_v * cos_v, 1e-12)
    tan2 = dr.maximum(1.0 - c2, 0.0) / c2
    g = 2.0 / (1.0 + dr.sqrt(1.0 + alpha * alpha * tan2))
    return dr.select(cos_vh * cos_v > 0.0, g, 0.0)


def ggx_alpha(roughness):
    import drjit as dr

    return dr.maximum(roughness * roughness, ALPHA_MIN)


def ggx_alphas(roughness, anisotropic: float):
    """``(alpha_u, alpha_v)`` of Mitsuba principled's anisotropic GGX (``anisotropic`` in [0, 1])."""
    import drjit as dr

    if not 0.0 <= anisotropic <= 1.0:
        raise ValueError(f"anisotropic {anisotropic}: must lie in [0, 1]")
    aspect = math.sqrt(1.0 - 0.9 * anisotropic)
    r2 = roughness * roughness
    return dr.maximum(r2 / aspect, ALPHA_MIN), dr.maximum(r2 * aspect, ALPHA_MIN)


def ggx_d_aniso(h_local, alpha_u, alpha_v):
    """Anisotropic GGX ``D(h)`` of a half-vector ``(h . t, h . b, h . n)`` (0 below the horizon)."""
    import drjit as dr

    x, y, z = h_local
    q = (x / alpha_u) ** 2 + (y / alpha_v) ** 2 + z * z
    return dr.select(z > 0.0, 1.0 / (math.pi * alpha_u * alpha_v * q * q), 0.0)


def smith_g1_aniso(v_local, cos_vh, alpha_u, alpha_v):
    """Smith masking of anisotropic GGX for a direction ``(v . t, v . b, v . n)``."""
    import drjit as dr

    x, y, z = v_local
    tan2_alpha2 = ((alpha_u * x) ** 2 + (alpha_v * y) ** 2) / dr.maximum(z * z, 1e-12)
    g = 2.0 / (1.0 + dr.sqrt(1.0 + tan2_alpha2))
    return dr.select(cos_vh * z > 0.0, g, 0.0)


@dataclass
class BRDFTerms:
    """The two lobes of :func:`eval_cos`, each already multiplied by ``cos(theta_o)``."""

    diffuse: object
    """``Array3f [N]``."""
    specular: object
    """``Array3f [N]``."""

    @property
    def total(self):
        return self.diffuse + self.specular


def eval_terms(p: BRDFParams, normal, wi, wo, specular: float = 0.5, tangent=None,
               anisotropic: float = 0.0) -> BRDFTerms:
    """Diffuse and specular parts of ``f(wi, wo) cos(theta_o)``; all vectors world-space unit
    ``Array3f [N]``; ``wi`` towards the viewer, ``wo`` towards the light. Zero unless both
    directions are above the surface. With a unit ``tangent`` (perpendicular to ``normal``)
    the specular lobe is anisotropic GGX with principled's ``anisotropic`` weight, rougher
    along the tangent (Mitsuba's ``dp/du``)."""
    import drjit as dr

    ns = jit()
    eta = eta_from_specular(specular)
    cos_i = dr.dot(normal, wi)
    cos_o = dr.dot(normal, wo)
    valid = (cos_i > 0.0) & (cos_o > 0.0)
    h = dr.normalize(wi + wo)
    cos_h = dr.dot(normal, h)
    cos_d = dr.dot(h, wo)  # = h . wi
    alpha = ggx_alpha(p.roughness)

    f_i = schlick_weight(cos_i)
    f_o = schlick_weight(cos_o)
    f_diff = (1.0 - 0.5 * f_i) * (1.0 - 0.5 * f_o)
    r_r = 2.0 * p.roughness * cos_d * cos_d
    f_retro = r_r * (f_o + f_i + f_o * f_i * (r_r - 1.0))
    diffuse = p.base_color * ((1.0 - p.metallic) * (1.0 / math.pi) * (f_diff + f_retro) * cos_o)

    F_die = fresnel_dielectric(cos_d, eta)
    w_d = schlick_weight(cos_d)
    F = ns.Array3f((1.0 - p.metallic) * F_die) + p.metallic * (p.base_color + (1.0 - p.base_color) * w_d)
    if tangent is None:
        D = ggx_d(cos_h, alpha)
        G = smith_g1(cos_i, dr.dot(wi, h), alpha) * smith_g1(cos_o, dr.dot(wo, h), alpha)
    else:
        bitangent = dr.cross(normal, tangent)
        a_u, a_v = ggx_alphas(p.roughness, anisotropic)

        def local(d):
            return dr.dot(d, tangent), dr.dot(d, bitangent), dr.dot(d, normal)

        D = ggx_d_aniso(local(h), a_u, a_v)
        G = (smith_g1_aniso(local(wi), dr.dot(wi, h), a_u, a_v)
             * smith_g1_aniso(local(wo), dr.dot(wo, h), a_u, a_v))
    spec = F * (D * G / (4.0 * dr.maximum(cos_i, 1e-8)))
    zero = ns.Array3f(0.0)
    return BRDFTerms(dr.select(valid, diffuse, zero), dr.select(valid & (cos_h > 0.0), spec, zero))


def eval_cos(p: BRDFParams, normal, wi, wo, specular: float = 0.5, tangent=None, anisotropic: float = 0.0):
    """``f(wi, wo) * cos(theta_o)``, ``Array3f [N]`` (Mitsuba's ``BSDF.eval`` convention)."""
    return eval_terms(p, normal, wi, wo, specular, tangent, anisotropic).total
