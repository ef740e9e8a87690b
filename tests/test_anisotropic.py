"""The noise-free anisotropic highlight (invrender.render.anisotropic) against Monte Carlo
integration of Mitsuba's own principled BSDF under the same SG light."""

import numpy as np
import pytest

import invrender  # noqa: F401  (sets up libLLVM before drjit)

# (base_color, roughness, metallic): only the specular lobe (a black dielectric, or a metal)
CASES = [((0.0, 0.0, 0.0), 0.3, 0.0), ((0.9, 0.6, 0.3), 0.45, 1.0)]


def _light():
    from invrender.light.sg import SGLobes

    rng = np.random.default_rng(3)
    axis = rng.normal(size=(6, 3))
    axis[:, 2] = np.abs(axis[:, 2]) + 0.3
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return SGLobes(axis, rng.uniform(4.0, 40.0, 6), rng.uniform(0.2, 2.0, (6, 3)))


@pytest.mark.parametrize("case", CASES)
def test_anisotropic_quadrature_matches_monte_carlo_of_mitsubas_principled(case):
    import drjit as dr
    import mitsuba as mi

    from invrender.appearance.brdf import BRDFParams
    from invrender.light.sg import SGLight
    from invrender.render.anisotropic import specular_quadrature
    from invrender.variant import jit

    ns = jit()
    base, rough, metal = case
    lobes = _light()
    rng = np.random.default_rng(5)
    n_pts, n_mc = 24, 1 << 15
    theta = rng.uniform(0.1, 1.2, n_pts)
    phi = rng.uniform(0, 2 * np.pi, n_pts)
    wi = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)

    def ours(anisotropic):
        z = dr.zeros(ns.Float, n_pts)
        p = BRDFParams(ns.Array3f(*base) + ns.Array3f(z, z, z), ns.Float(rough) + z, ns.Float(metal) + z)
        normal = ns.Array3f(0.0, 0.0, 1.0) + ns.Array3f(z, z, z)
        tangent = ns.Array3f(1.0, 0.0, 0.0) + ns.Array3f(z, z, z)
        iso, (an,) = specular_quadrature(SGLight.from_lobes(lobes), p, normal, ns.Array3f(wi.T.astype(np.float32)),
                                         [tangent], anisotropic, 0.5)
        return iso, an

    def reference(anisotropic):
        bsdf = mi.load_dict({"type": "principled", "base_color": {"type": "rgb", "value": list(base)},
                             "roughness": rough, "metallic": metal, "specular": 0.5, "anisotropic": anisotropic})
        si = dr.zeros(mi.SurfaceInteraction3f, n_pts * n_mc)
        si.wi = mi.Vector3f(np.repeat(wi, n_mc, 0).T)
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))  # s = (1, 0, 0): the tangent above
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(1, n_pts * n_mc)
        bs, weight = bsdf.sample(mi.BSDFContext(), si, sampler.next_1d(), sampler.next_2d())
        wo = np.array(bs.wo).T
        val = np.array(weight).T * lobes.radiance(wo)
        val[~np.isfinite(val).all(1)] = 0
        val = val.reshape(n_pts, n_mc, 3)
        return val.mean(1), val.std(1) / np.sqrt(n_mc)

    iso, an = ours(0.8)
    ref_iso, se_iso = reference(0.0)
    ref_an, se_an = reference(0.8)
    scale = ref_iso.mean()
    # each lobe within 5 % of the mean highlight (quadrature error + the reference's noise;
    # measured 1-4 % with the default 256 directions, 25 % at 128)
    assert np.abs(iso - ref_iso).max() < 0.05 * scale + 4 * se_iso.max(), np.abs(iso - ref_iso).max() / scale
    assert np.abs(an - ref_an).max() < 0.05 * scale + 4 * se_an.max(), np.abs(an - ref_an).max() / scale
    # and the change anisotropy makes, which is what the diagnosis fits: far above the error
    change, ref_change = an - iso, ref_an - ref_iso
    assert np.abs(ref_change).mean() > 0.05 * scale
    err = np.abs(change - ref_change).mean() / np.abs(ref_change).mean()
    print(f"change error {err:.3f} of its mean magnitude")
    assert err < 0.1  # measured 0.02-0.05
    assert np.corrcoef(change.ravel(), ref_change.ravel())[0, 1] > 0.99


def _cylindrical_uv(vertices, axis, centre):
    """u = azimuth about *axis* through *centre*, v = height: Mitsuba's dp/du runs around the axis."""
    a = axis / np.linalg.norm(axis)
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    q = vertices - centre
    height = q @ a
    return np.stack([np.arctan2(q @ e2, q @ e1) / (2 * np.pi) + 0.5,
                     (height - height.min()) / max(np.ptp(height), 1e-8)], -1).astype(np.float32)


def test_rendered_anisotropic_change_matches_mitsuba_path_tracing(blob_material_run, blob_capture):
    """``ModelBuffers.anisotropic_change`` of the tiny fitted blob against the difference of
    two Mitsuba path-traced renders of its baked asset (direct light, shadows, the fitted
    light as an envmap), principled with and without ``anisotropic``, the tangents from
    cylindrical UVs about the same axis: same pattern and scale, for the field brushed
    around the axis (u the angle) and for the one brushed along it (u the height)."""
    from scipy import ndimage

    from invrender.data.image_io import read_exr
    from invrender.diagnose.buffers import PROBE_ANISOTROPIC, load_fitted_run, render_buffers
    from invrender.diagnose.effects import corr
    from invrender.diagnose.where import luminance
    from invrender.export.asset import bake_asset
    from invrender.render.scene import attributed_mesh, perspective_sensor, principled_attribute_bsdf, world_c2w
    from invrender.variant import set_variant

    run, _ = blob_material_run
    fitted = load_fitted_run(run, blob_capture)
    buf = render_buffers(fitted, quiet=True)
    n_axes = len(buf.anisotropic_axes)
    assert n_axes == 3 and buf.anisotropic_change.shape == (2 * n_axes, *buf.radiance.shape)
    mi = set_variant()
    vs = fitted.vs
    asset = bake_asset(fitted.model, fitted.phys, vs, 96)
    axis = buf.anisotropic_axes[0]
    centre = asset.vertices.mean(0)
    env = read_exr(run / "envmap.exr")[..., :3]
    emitter = {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env, np.float32))}
    integrator = mi.load_dict({"type": "path", "max_depth": 2, "hide_emitters": True})
    uv = _cylindrical_uv(asset.vertices, axis, centre)
    meshes = [attributed_mesh(mi, "object", asset.vertices, asset.faces, asset.normals, asset.albedo, asset.roughness,
                              asset.metallic, principled_attribute_bsdf(asset.specular, a), uv=u)
              for a, u in ((0.0, uv), (PROBE_ANISOTROPIC, uv), (PROBE_ANISOTROPIC, uv[:, ::-1].copy()))]
    h, w = vs.resolution
    fields = {"around": 0, "along": n_axes}  # field index of axis 0, brushed around it or along it
    ours, ref, inside, n_bad = {k: [] for k in fields}, {k: [] for k in fields}, [], []
    for v in (0, 5, 10):
        sensor = perspective_sensor(mi, vs.K[v], world_c2w(vs, v), w, h, 4096)
        iso, *brushed = (np.array(mi.render(mi.load_dict({"type": "scene", "sensor": sensor, "object": m, "env": emitter}),
                                            seed=v, spp=4096, integrator=integrator), np.float32)[..., :3] for m in meshes)
        # Mitsuba's principled BSDF can return a rare non-finite sample (one suite run of the
        # fourteenth session had one NaN pixel at 4096 spp, which the filter spread): such
        # pixels are left out with the filter's reach, and must stay rare
        diffs = [luminance(an - iso) for an in brushed]
        bad = ~np.isfinite(diffs[0]) | ~np.isfinite(diffs[1])
        n_bad.append(int(bad.sum()))
        for (name, i), diff in zip(fields.items(), diffs):
            ref[name].append(ndimage.gaussian_filter(np.where(bad, 0.0, diff), 1.0))
            ours[name].append(ndimage.gaussian_filter(luminance(buf.anisotropic_change[i][v] * buf.coverage[v][..., None]), 1.0))
        inside.append(ndimage.binary_erosion(buf.hit[v], iterations=2) & ~ndimage.binary_dilation(bad, np.ones((9, 9), bool)))
    assert sum(n_bad) <= 3, n_bad
    inside = np.stack(inside)
    mine = {k: np.stack(ours[k])[inside] for k in fields}
    for name in fields:
        o, r = mine[name], np.stack(ref[name])[inside]
        c = corr(o, r)
        gain = float((o * r).sum() / (o * o).sum())
        print(f"{name}: correlation {c:.3f}, Mitsuba / ours {gain:.3f}, |change| {np.abs(r).mean():.4f}")
        assert np.abs(r).mean() > 1e-3
        assert c > 0.8
        assert 0.75 < gain < 1.33
    # the two brushings are different changes of the image
    print(f"around against along: correlation {corr(mine['around'], mine['along']):.3f}")
    assert corr(mine["around"], mine["along"]) < 0.8
