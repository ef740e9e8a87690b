"""Spherical-Gaussian light (invrender.light.sg) and SG shading (invrender.render.sg_shading)
against numerical integration."""

import numpy as np
import pytest

import invrender  # noqa: F401
from invrender.light.envmap import equirect_directions, pixel_solid_angles
from invrender.light.sg import SGLobes, fibonacci_sphere, initial_lobes, lobes_to_envmap, sg_product


def _random_lobes(k, seed, sharp_range=(2.0, 60.0)):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(k, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    sharp = np.exp(rng.uniform(np.log(sharp_range[0]), np.log(sharp_range[1]), k))
    amp = rng.uniform(0.2, 2.0, (k, 3))
    return SGLobes(axis, sharp, amp)


def _quadrature(h=1024):
    d = equirect_directions(h, 2 * h).reshape(-1, 3)
    sa = pixel_solid_angles(h, 2 * h).reshape(-1)
    return d, sa


def test_fibonacci_and_initial_light_are_uniform():
    a = fibonacci_sphere(128)
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0)
    assert np.linalg.norm(a.mean(0)) < 0.02
    lobes = initial_lobes(128, radiance=0.5)
    d, sa = _quadrature(128)
    L = lobes.radiance(d)[:, 0]
    assert abs(np.sum(L * sa) / (4 * np.pi) - 0.5) < 0.01
    assert L.std() / L.mean() < 0.05


def test_integral_and_product_closed_forms():
    lobes = _random_lobes(5, 1)
    d, sa = _quadrature()
    for j in range(lobes.count):
        one = SGLobes(lobes.axis[j:j + 1], lobes.sharpness[j:j + 1], lobes.amplitude[j:j + 1])
        num = np.sum(one.radiance(d) * sa[:, None], 0)
        assert np.allclose(one.integral()[0], num, rtol=2e-3)
    a, s, m = sg_product(lobes.axis[0], lobes.sharpness[0], lobes.amplitude[0],
                         lobes.axis[1], lobes.sharpness[1], lobes.amplitude[1])
    prod = SGLobes(a[None], np.array([s]), m[None])
    pa = SGLobes(lobes.axis[:1], lobes.sharpness[:1], lobes.amplitude[:1]).radiance(d[:1000])
    pb = SGLobes(lobes.axis[1:2], lobes.sharpness[1:2], lobes.amplitude[1:2]).radiance(d[:1000])
    assert np.allclose(prod.radiance(d[:1000]), pa * pb, rtol=1e-6, atol=1e-12)


def test_array_round_trip_and_rotation():
    lobes = _random_lobes(7, 2)
    back = SGLobes.from_array(lobes.to_array())
    assert np.allclose(back.axis, lobes.axis, atol=1e-6) and np.allclose(back.amplitude, lobes.amplitude, rtol=1e-6)
    r = lobes.rotated_y(90.0)
    assert np.allclose(r.axis[:, 1], lobes.axis[:, 1])
    env = lobes_to_envmap(lobes, 64, 128)
    assert env.shape == (64, 128, 3) and env.dtype == np.float32
    with pytest.raises(ValueError, match="K, 7"):
        SGLobes.from_array(np.zeros((3, 6)))


def _mc_reference(lobes, base, rough, metal, n, v):
    """Quadrature over the sphere of f(v, w) cos(w) L(w) with the exact BRDF."""
    import drjit as dr

    from invrender.appearance.brdf import BRDFParams, eval_terms
    from invrender.variant import jit

    ns = jit()
    d, sa = _quadrature(1024)
    L = lobes.radiance(d)
    m = len(sa)
    p = BRDFParams(ns.Array3f(*base) + dr.zeros(ns.Array3f, m), ns.Float(rough) + dr.zeros(ns.Float, m),
                   ns.Float(metal) + dr.zeros(ns.Float, m))
    t = eval_terms(p, ns.Array3f(*map(float, n)), ns.Array3f(*map(float, v)), ns.Array3f(d.T.astype(np.float32)))
    w = (sa[:, None] * L)
    return (np.sum(np.array(t.diffuse).T * w, 0), np.sum(np.array(t.specular).T * w, 0))


def test_sg_shading_against_numerical_integration():
    from invrender.appearance.brdf import BRDFParams
    from invrender.light.sg import SGLight
    from invrender.render.sg_shading import shade_sg
    from invrender.variant import jit

    ns = jit()
    lobes = _random_lobes(6, 3)
    rng = np.random.default_rng(4)
    cases = []
    for base, rough, metal in [((0.75, 0.25, 0.12), 0.2, 0.0), ((0.15, 0.35, 0.7), 0.6, 0.0),
                               ((0.9, 0.6, 0.3), 0.35, 1.0), ((0.5, 0.5, 0.5), 0.45, 0.3)]:
        for _ in range(3):
            n = rng.normal(size=3); n /= np.linalg.norm(n)
            v = rng.normal(size=3); v /= np.linalg.norm(v)
            if v @ n < 0.2:
                v = v - (v @ n - 0.2 - rng.uniform(0, 0.7)) * n
                v /= np.linalg.norm(v)
            cases.append((base, rough, metal, n, v))
    p = BRDFParams(ns.Array3f(np.array([c[0] for c in cases], np.float32).T),
                   ns.Float(np.array([c[1] for c in cases], np.float32)),
                   ns.Float(np.array([c[2] for c in cases], np.float32)))
    nrm = ns.Array3f(np.array([c[3] for c in cases], np.float32).T)
    view = ns.Array3f(np.array([c[4] for c in cases], np.float32).T)
    refs = [_mc_reference(lobes, base, rough, metal, n, v) for base, rough, metal, n, v in cases]
    spec_mean = {}
    for model in ("sg_product", "split_sum"):
        sh = shade_sg(SGLight.from_lobes(lobes), p, nrm, view, specular_model=model)
        dif, spc = np.array(sh.diffuse).T, np.array(sh.specular).T
        errs_d, errs_s, errs_t = [], [], []
        for i, ((base, rough, metal, n, v), (rd, rs)) in enumerate(zip(cases, refs)):
            tot = rd + rs
            errs_t.append(np.abs(dif[i] + spc[i] - tot).max() / tot.max())
            if metal == 0:
                errs_d.append(np.abs(dif[i] - rd).max() / rd.max())
            errs_s.append(np.abs(spc[i] - rs).max() / max(rs.max(), 0.05 * tot.max()))
        print(f"SG shading ({model}) vs quadrature: diffuse rel. err mean {np.mean(errs_d):.3f} max "
              f"{np.max(errs_d):.3f}; specular mean {np.mean(errs_s):.3f} max {np.max(errs_s):.3f}; total mean "
              f"{np.mean(errs_t):.3f} max {np.max(errs_t):.3f}")
        assert np.max(errs_d) < 0.05
        assert np.mean(errs_s) < 0.2 and np.mean(errs_t) < 0.1
        spec_mean[model] = np.mean(errs_s)
    # measured: diffuse mean 0.5 %, max 2.0 %; specular mean 14.7 % with sg_product, 12.7 % with
    # split_sum, max 38.5 % for both (a metal under a sharp lobe: the shape of the isotropic
    # warp, which split_sum keeps; its gain is the lobe's energy, largest under broad light)
    assert spec_mean["split_sum"] < 0.95 * spec_mean["sg_product"]


def test_each_lobes_share_of_the_shading_is_the_shading_under_that_lobe_alone():
    """``shade_sg_lobes`` (what the diagnosis's light refit solves with) is the shading lobe by
    lobe, point-major: lobe k's share is ``shade_sg`` under lobe k alone, with its visibility,
    for both specular models, and the shares sum to ``shade_sg``."""
    from invrender.appearance.brdf import BRDFParams
    from invrender.light.sg import SGLight
    from invrender.render.sg_shading import shade_sg, shade_sg_lobes
    from invrender.variant import jit

    ns = jit()
    k, n_pts = 6, 5
    lobes = _random_lobes(k, 7)
    rng = np.random.default_rng(8)
    nrm = rng.normal(size=(n_pts, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    view = nrm + 0.6 * rng.normal(size=(n_pts, 3))
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    vis = rng.uniform(0.2, 1.0, size=(n_pts, k)).astype(np.float32)
    f32 = np.float32
    p = BRDFParams(ns.Array3f(rng.uniform(0.1, 0.9, (3, n_pts)).astype(f32)),
                   ns.Float(rng.uniform(0.2, 0.8, n_pts).astype(f32)), ns.Float(rng.uniform(0, 1, n_pts).astype(f32)))
    n_dr, v_dr = ns.Array3f(nrm.T.astype(f32)), ns.Array3f(view.T.astype(f32))
    for model in ("sg_product", "split_sum"):
        per = shade_sg_lobes(SGLight.from_lobes(lobes), p, n_dr, v_dr, visibility=ns.Float(vis.reshape(-1)),
                             specular_model=model)
        dif = np.array(per.diffuse).T.reshape(n_pts, k, 3)
        spc = np.array(per.specular).T.reshape(n_pts, k, 3)
        whole = shade_sg(SGLight.from_lobes(lobes), p, n_dr, v_dr, visibility=ns.Float(vis.reshape(-1)),
                         specular_model=model)
        np.testing.assert_allclose(dif.sum(1) + spc.sum(1), np.array(whole.total).T, rtol=1e-5, atol=1e-7)
        for j in range(k):
            one = SGLobes(lobes.axis[j:j + 1], lobes.sharpness[j:j + 1], lobes.amplitude[j:j + 1])
            alone = shade_sg(SGLight.from_lobes(one), p, n_dr, v_dr, visibility=ns.Float(vis[:, j].copy()),
                             specular_model=model)
            np.testing.assert_allclose(dif[:, j], np.array(alone.diffuse).T, rtol=1e-5, atol=1e-8)
            np.testing.assert_allclose(spc[:, j], np.array(alone.specular).T, rtol=1e-4, atol=1e-8)


def test_a_lobe_on_a_near_sphere_seen_from_inside_matches_the_ray_traced_sphere():
    """``proxy_sphere_lobes`` (the near-field light of the diagnosis's parallax probe) against
    ray tracing: a sphere of radius R whose surface radiance is an SG of the direction from
    the centre sends along each direction w from a point x inside it that SG taken where the
    ray x + t w leaves the sphere. The warped lobe matches it within 8 % of its peak at R = 2
    and 2.5 % at R = 4, everywhere; the distant lobe (no parallax) is off by most of its peak."""
    import drjit as dr

    from invrender.light.sg import SGLight, proxy_sphere_lobes
    from invrender.variant import jit

    ns = jit()
    w = fibonacci_sphere(100_000)
    x = np.array([[0.6, 0.2, -0.3], [0.0, -0.8, 0.1], [0.3, 0.3, 0.3], [0.9, 0.0, 0.0]])
    lobes = SGLobes(fibonacci_sphere(7), np.full(7, 81.0), np.ones((7, 3)))
    light = SGLight.from_lobes(lobes)
    for radius, tol in ((2.0, 0.08), (4.0, 0.025)):
        worst_warped = worst_distant = 0.0
        axis, sharp = proxy_sphere_lobes(light, ns.Array3f(x.T.astype(np.float32)), radius)
        axis = np.array(axis, np.float64).T.reshape(len(x), 7, 3)
        sharp = np.array(sharp, np.float64).reshape(len(x), 7)
        assert dr.width(light.sharpness) == 7
        for i, xi in enumerate(x):
            xw = w @ xi
            t = -xw + np.sqrt(xw ** 2 - xi @ xi + radius ** 2)
            u = (xi + t[:, None] * w) / radius  # where each ray leaves the sphere
            for k in range(7):
                traced = np.exp(lobes.sharpness[k] * (u @ lobes.axis[k] - 1.0))
                warped = np.exp(sharp[i, k] * (w @ axis[i, k] - 1.0))
                distant = np.exp(lobes.sharpness[k] * (w @ lobes.axis[k] - 1.0))
                worst_warped = max(worst_warped, np.abs(warped - traced).max())
                worst_distant = max(worst_distant, np.abs(distant - traced).max())
        print(f"R = {radius}: warped lobe off by {worst_warped:.4f} of its peak at most, distant {worst_distant:.4f}")
        assert worst_warped < tol and worst_distant > 0.8
    axis, sharp = proxy_sphere_lobes(light, ns.Array3f(x.T.astype(np.float32)), 1e5)
    np.testing.assert_allclose(np.array(axis).T.reshape(len(x), 7, 3), np.broadcast_to(lobes.axis, (len(x), 7, 3)),
                               atol=1e-4)
    np.testing.assert_allclose(np.array(sharp).reshape(len(x), 7), 81.0, rtol=1e-3)
    with pytest.raises(ValueError, match="radius"):
        proxy_sphere_lobes(light, ns.Array3f(x.T.astype(np.float32)), 0.0)


def test_split_sum_specular_is_exact_under_a_constant_light():
    """Under a constant sky the split-sum specular is the lobe's directional albedo, which the
    tables hold: against quadrature of the exact BRDF over the sphere, for rough, grazing and
    metallic lobes, where the SG product's isotropic warp loses energy."""
    from invrender.appearance.brdf import BRDFParams
    from invrender.light.sg import SGLight
    from invrender.render.sg_shading import shade_sg
    from invrender.variant import jit

    ns = jit()
    sky = SGLobes(np.array([[0.0, 0.0, 1.0]]), np.array([1e-4]), np.array([[1.0, 1.0, 1.0]]))  # within 0.02 % of 1
    cases = [((0.8, 0.4, 0.2), r, m, c) for r in (0.3, 0.6, 0.95) for m in (0.0, 1.0) for c in (0.1, 0.45, 0.9)]
    n = np.array([0.0, 0.0, 1.0])
    views = [np.array([np.sqrt(1 - c * c), 0.0, c]) for *_, c in cases]
    p = BRDFParams(ns.Array3f(np.array([c[0] for c in cases], np.float32).T),
                   ns.Float(np.array([c[1] for c in cases], np.float32)),
                   ns.Float(np.array([c[2] for c in cases], np.float32)))
    nrm = ns.Array3f(np.tile(n, (len(cases), 1)).T.astype(np.float32))
    view = ns.Array3f(np.array(views, np.float32).T)
    ref = np.array([_mc_reference(sky, base, r, m, n, v)[1] for (base, r, m, _), v in zip(cases, views)])
    errs = {}
    for model in ("split_sum", "sg_product"):
        ours = np.array(shade_sg(SGLight.from_lobes(sky), p, nrm, view, specular_model=model).specular).T
        errs[model] = np.abs(ours - ref).max(-1) / ref.max(-1)
        print(f"{model} under a constant sky: specular rel. err mean {errs[model].mean():.3f} max {errs[model].max():.3f}")
    # measured: split_sum mean 0.1 %, max 0.1 %; sg_product mean 25 %, max 96 % (grazing, rough)
    assert errs["split_sum"].max() < 0.02
    assert errs["sg_product"].max() > 0.1  # the reference can tell the two apart


def test_envmap_to_lobes_recovers_an_sg_map():
    from invrender.light.sg import SGFitConfig, envmap_fit_error, envmap_to_lobes

    truth = _random_lobes(6, 5, sharp_range=(3.0, 40.0))
    env = lobes_to_envmap(truth, 64, 128) + 0.05
    lobes, err = envmap_to_lobes(env, SGFitConfig(lobes=32, iters=400, height=32))
    assert lobes.count == 32 and np.all(lobes.sharpness > 0) and np.all(lobes.amplitude >= 0)
    full = envmap_fit_error(lobes, env)
    init = envmap_fit_error(initial_lobes(32, radiance=float(env.mean())), env)
    assert full["rel_l2"] < 0.12 and full["rel_l2"] < 0.3 * init["rel_l2"], (full, init)
    assert abs(full["energy_ratio"] - 1.0) < 0.05


def test_the_fit_grid_keeps_a_small_suns_energy_wherever_it_falls():
    """The map is area-averaged onto the fit grid by solid angle: a 2 x 2 texel sun keeps its
    radiance x solid angle at any position, poles and the wrap column included (a bilinear
    zoom dropped it between grid points and inflated it on the pole row), and a smooth map
    keeps its values."""
    from invrender.light.sg import _downsample_env

    H, W = 512, 1024
    for row, col in ((150, 350), (153, 353), (160, 320), (0, 0), (510, 5), (255, 1022)):
        env = np.zeros((H, W, 3))
        env[row:row + 2, col:col + 2] = 1e4
        small = _downsample_env(env, 48)
        assert small.shape == (48, 96, 3)
        kept = (small * pixel_solid_angles(48, 96)[..., None]).sum() / (env * pixel_solid_angles(H, W)[..., None]).sum()
        assert kept == pytest.approx(1.0, abs=1e-9), (row, col)
    broad = _random_lobes(3, 4, sharp_range=(1.0, 5.0))
    np.testing.assert_allclose(_downsample_env(lobes_to_envmap(broad, H, W), 48), lobes_to_envmap(broad, 48, 96),
                               rtol=0.03, atol=0.01)  # texel means against point values


@pytest.mark.skipif(not __import__("pathlib").Path(__file__).parents[2].joinpath("shared/data/envmaps").is_dir(),
                    reason="../shared/data/envmaps absent")
def test_physg_fit_convention_matches_its_map():
    """PhySG's own SG fit, with axes mapped as documented in scripts/bench_sg.py, matches
    its map better than under any other axis permutation."""
    from pathlib import Path

    from invrender.data.image_io import read_exr
    from invrender.light.sg import envmap_fit_error, load_reference_fit

    root = Path(__file__).parents[2] / "shared/data/envmaps"
    env = read_exr(root / "physg_envmap1.exr")[::4, ::4]
    ours = envmap_fit_error(load_reference_fit(root / "physg_envmap1_sg100.npy"), env)["rel_l2"]
    raw = np.load(root / "physg_envmap1_sg100.npy").astype(np.float64)
    raw[:, 4:] = np.abs(raw[:, 4:])
    assert ours < 0.5 and ours < 0.5 * envmap_fit_error(SGLobes.from_array(raw), env)["rel_l2"]


def test_sg_shading_matches_a_mitsuba_render():
    """The whole chain at once: SG light -> equirect map -> Mitsuba's envmap emitter, and a
    sphere with Mitsuba's principled BSDF, path traced; against shade_sg at the same pixels."""
    import drjit as dr
    import mitsuba as mi

    from invrender.appearance.brdf import BRDFParams
    from invrender.light.sg import SGLight
    from invrender.render.sg_shading import shade_sg
    from invrender.variant import jit

    ns = jit()
    lobes = _random_lobes(5, 8, sharp_range=(3.0, 20.0))
    env = lobes_to_envmap(lobes, 256, 512)
    base, rough = (0.6, 0.4, 0.3), 0.5
    res = 24
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "env": {"type": "envmap", "bitmap": mi.Bitmap(env)},
        "ball": {"type": "sphere", "radius": 1.0,
                 "bsdf": {"type": "principled", "base_color": {"type": "rgb", "value": list(base)},
                          "roughness": rough, "metallic": 0.0}},
        "sensor": {"type": "perspective", "fov": 35.0,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0.5, 1.0, 4.0], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 256}},
    })
    img = np.array(mi.render(scene, seed=3), np.float32).reshape(-1, 3)
    # pixel-centre rays of the same sensor, intersected with the unit sphere
    idx = np.arange(res * res)
    pos = mi.Point2f(((idx % res) + 0.5) / res, ((idx // res) + 0.5) / res)
    ray, _ = scene.sensors()[0].sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    o, d = np.array(ray.o).T, np.array(ray.d).T
    b = np.sum(o * d, 1)
    disc = b * b - (np.sum(o * o, 1) - 1.0)
    t = -b - np.sqrt(np.maximum(disc, 0))
    hit = disc > 0.05  # away from the silhouette, where pixels are partly covered
    x = o[hit] + t[hit, None] * d[hit]
    m = int(hit.sum())
    p = BRDFParams(ns.Array3f(*base) + dr.zeros(ns.Array3f, m), ns.Float(rough) + dr.zeros(ns.Float, m),
                   dr.zeros(ns.Float, m))
    sh = shade_sg(SGLight.from_lobes(lobes), p, ns.Array3f(x.T.astype(np.float32)),
                  ns.Array3f((-d[hit]).T.astype(np.float32)))
    ours = np.array(sh.total).T
    ref = img[hit]
    rel_mean = np.abs(ours.mean(0) - ref.mean(0)) / ref.mean(0)
    rel_px = np.abs(ours - ref).mean() / ref.mean()
    print(f"SG shading vs Mitsuba path tracing (sphere, {m} px): mean rel. err {rel_mean.max():.3f}, "
          f"per-pixel rel. err {rel_px:.3f}")
    assert rel_mean.max() < 0.03 and rel_px < 0.08


def test_lobe_visibility_against_the_integral_over_each_lobe():
    """A ball floating over points of a floor shadows part of each light lobe: the per-lobe
    visibility from the traced directions approaches the lobe- and cosine-weighted integral
    of the true visibility (dense quadrature, exact ray-ball test), and the default number of
    directions is closer to it than the 32 of the first version."""
    import dataclasses

    from invrender.geometry.sdf import SphereSDF
    from invrender.light.sg import SGLight
    from invrender.render.visibility import VisibilityConfig, lobe_visibility, trace_visibility
    from invrender.variant import jit

    ns = jit()
    centre, radius = np.array([0.0, 0.45, 0.0]), 0.3
    rng = np.random.default_rng(4)
    x = np.c_[rng.uniform(-0.5, 0.5, 64), np.zeros(64), rng.uniform(-0.5, 0.5, 64)]  # the floor y = 0
    normal = np.tile([0.0, 1.0, 0.0], (64, 1))
    lobes = _random_lobes(12, 7, (4.0, 40.0))
    axis = lobes.axis.copy()
    axis[:, 1] = np.abs(axis[:, 1]) + 0.5  # from above, where the ball is
    lobes = SGLobes(axis / np.linalg.norm(axis, axis=1, keepdims=True), lobes.sharpness, lobes.amplitude)
    # reference: 20k directions over the upper hemisphere, the ball hit analytically
    d = fibonacci_sphere(40000)
    d = d[d[:, 1] > 0]
    oc = x[:, None, :] - centre  # [P, 1, 3]
    b = np.einsum("pjc,jc->pj", np.broadcast_to(oc, (64, len(d), 3)), d)
    disc = b * b - ((oc * oc).sum(-1) - radius ** 2)
    blocked = (disc > 0) & (-b - np.sqrt(np.maximum(disc, 0)) > 0)
    w = np.exp(lobes.sharpness[None, :] * (d @ lobes.axis.T - 1.0)) * d[:, 1:2]  # [J, K]
    reference = ((~blocked).astype(float) @ w) / w.sum(0)  # [P, K]
    assert 0.1 < reference.mean() < 0.95  # the ball shadows part of the light

    light = SGLight.from_lobes(lobes)

    def estimate(cfg):
        xs = ns.Array3f(x.T.astype(np.float32))
        ns_ = ns.Array3f(normal.T.astype(np.float32))
        samples = trace_visibility(SphereSDF(tuple(centre), radius), xs, ns_, cfg)
        return np.array(lobe_visibility(light, ns_, samples, cfg)).reshape(64, -1)

    default = VisibilityConfig()
    err_default = np.abs(estimate(dataclasses.replace(default, offset=1e-4)) - reference).mean()
    err_32 = np.abs(estimate(dataclasses.replace(default, offset=1e-4, directions=32)) - reference).mean()
    err_256 = np.abs(estimate(dataclasses.replace(default, offset=1e-4, directions=256)) - reference).mean()
    print(f"mean |V_k error|: 32 dirs {err_32:.4f}, default ({default.directions}) {err_default:.4f}, 256 {err_256:.4f}")
    assert err_256 < err_default < err_32
    assert err_256 < 0.03
