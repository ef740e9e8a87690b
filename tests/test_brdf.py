"""The BRDF (invrender.appearance.brdf) against Mitsuba's own principled BSDF."""

import numpy as np
import pytest

import invrender  # noqa: F401  (sets up libLLVM before drjit)

# (base_color, roughness, metallic, specular)
CASES = [
    ((0.75, 0.25, 0.12), 0.2, 0.0, 0.5),
    ((0.15, 0.35, 0.70), 0.6, 0.0, 0.5),
    ((0.9, 0.6, 0.3), 0.35, 1.0, 0.5),
    ((0.5, 0.5, 0.5), 0.8, 0.4, 0.3),
    ((0.2, 0.8, 0.4), 0.05, 0.0, 0.8),
]


def _directions(rng, n, upper=True):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    if upper:
        d[:, 2] = np.abs(d[:, 2])
    return d


@pytest.mark.parametrize("case", CASES)
def test_brdf_matches_mitsuba_principled(case):
    import drjit as dr
    import mitsuba as mi

    from invrender.appearance.brdf import BRDFParams, eval_cos
    from invrender.variant import jit

    ns = jit()
    base, rough, metal, spec = case
    rng = np.random.default_rng(7)
    n = 4000
    wi = _directions(rng, n)
    wo = _directions(rng, n, upper=False)  # a quarter below the horizon: must give 0
    wo[: n // 4 * 3, 2] = np.abs(wo[: n // 4 * 3, 2])

    bsdf = mi.load_dict({"type": "principled", "base_color": {"type": "rgb", "value": list(base)},
                         "roughness": rough, "metallic": metal, "specular": spec})
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(wi.T)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    ref = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(wo.T))).T  # [n, 3]

    p = BRDFParams(ns.Array3f(*base) + ns.Array3f(dr.zeros(ns.Float, n)), ns.Float(rough) + dr.zeros(ns.Float, n),
                   ns.Float(metal) + dr.zeros(ns.Float, n))
    ours = np.array(eval_cos(p, ns.Array3f(0, 0, 1), ns.Array3f(wi.T.astype(np.float32)),
                             ns.Array3f(wo.T.astype(np.float32)), specular=spec)).T

    assert np.all(ours[wo[:, 2] <= 0] == 0)
    assert np.all(ref[wo[:, 2] <= 0] == 0)
    # relative to the value, with a floor for near-zero values
    err = np.abs(ours - ref) / np.maximum(np.abs(ref), 1e-2)
    assert np.isfinite(ours).all()
    print(f"max relative error {err.max():.2e}")
    assert err.max() < 1e-3, (err.max(), np.unravel_index(err.argmax(), err.shape))


@pytest.mark.parametrize("case", CASES[:3])
@pytest.mark.parametrize("anisotropic", [0.5, 1.0])
def test_anisotropic_brdf_matches_mitsuba_principled(case, anisotropic):
    """The anisotropic lobe (the diagnosis's `anisotropy` extension) against Mitsuba's
    principled with ``anisotropic`` set; the tangent is the shading frame's ``s``."""
    import drjit as dr
    import mitsuba as mi

    from invrender.appearance.brdf import BRDFParams, eval_cos
    from invrender.variant import jit

    ns = jit()
    base, rough, metal, spec = case
    rng = np.random.default_rng(11)
    n = 4000
    wi, wo = _directions(rng, n), _directions(rng, n)
    bsdf = mi.load_dict({"type": "principled", "base_color": {"type": "rgb", "value": list(base)},
                         "roughness": rough, "metallic": metal, "specular": spec, "anisotropic": anisotropic})
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(wi.T)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    tangent = np.array(si.sh_frame.s).T[0]
    assert np.allclose(np.abs(tangent), [1, 0, 0])
    ref = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(wo.T))).T

    p = BRDFParams(ns.Array3f(*base) + ns.Array3f(dr.zeros(ns.Float, n)), ns.Float(rough) + dr.zeros(ns.Float, n),
                   ns.Float(metal) + dr.zeros(ns.Float, n))
    args = (p, ns.Array3f(0, 0, 1), ns.Array3f(wi.T.astype(np.float32)), ns.Array3f(wo.T.astype(np.float32)))
    ours = np.array(eval_cos(*args, specular=spec, tangent=ns.Array3f(*map(float, tangent)), anisotropic=anisotropic)).T
    iso = np.array(eval_cos(*args, specular=spec)).T
    err = np.abs(ours - ref) / np.maximum(np.abs(ref), 1e-2)
    assert np.isfinite(ours).all()
    assert err.max() < 1e-3, (err.max(), np.unravel_index(err.argmax(), err.shape))
    # and the anisotropy matters at these directions (the test would notice an ignored tangent)
    assert (np.abs(iso - ref) / np.maximum(np.abs(ref), 1e-2)).max() > 0.1
