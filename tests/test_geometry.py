"""Neural SDF, sphere tracing and IDR's implicit differentiation, against analytic references
and central finite differences."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from invrender.geometry.sdf import BoxSDF, SDFConfig, SDFNetwork, SphereSDF
from invrender.geometry.trace import TraceConfig, sphere_trace
from invrender.variant import jit

TINY_HASH = SDFConfig(hash_levels=6, hash_log2_size=12, hash_max_resolution=48)


def _ns():
    return jit()


def _rays(n=4000, seed=0, origin=(0.3, 0.2, 2.5), spread=0.7):
    rng = np.random.default_rng(seed)
    o = np.tile(origin, (n, 1)).astype(np.float64)
    d = rng.uniform(-spread, spread, (n, 3)) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def _perturbed_net(cfg, seed=3):
    """A network whose encoding actually matters (hash features / weights randomised)."""
    ns = _ns()
    net = SDFNetwork(cfg)
    rng = np.random.default_rng(seed)
    if cfg.encoding == "hashgrid":
        import drjit as dr

        net.encoding.table = ns.Float(rng.uniform(-0.05, 0.05, dr.width(net.encoding.table)).astype(np.float32))
        W = np.array(net.mlp.weights[0])
        W[:, 3:] = rng.normal(0, 0.3, W[:, 3:].shape)
        net.mlp.weights[0] = ns.TensorXf(W.astype(np.float32))
    return net


@pytest.mark.parametrize("cfg", [TINY_HASH, dataclasses.replace(SDFConfig.idr(), hidden=32, layers=4, skip=(2,), feature_dim=8, init_steps=0)],
                         ids=["hashgrid", "frequency"])
def test_network_gradient_matches_finite_differences(cfg):
    ns = _ns()
    net = _perturbed_net(cfg)
    rng = np.random.default_rng(1)
    P = rng.uniform(-0.8, 0.8, (64, 3))
    g = np.array(net(ns.Array3f(P.T.astype(np.float32)), with_gradient=True).gradient).T
    eps = 2e-4 if cfg.encoding == "hashgrid" else 1e-3  # stay inside a grid cell (finest 2/48)
    fd = np.zeros_like(P)
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        fp = np.array(net.distance(ns.Array3f((P + e).T.astype(np.float32))), np.float64)
        fm = np.array(net.distance(ns.Array3f((P - e).T.astype(np.float32))), np.float64)
        fd[:, i] = (fp - fm) / (2 * eps)
    rel = np.linalg.norm(g - fd, axis=1) / np.maximum(np.linalg.norm(fd, axis=1), 1e-3)
    # float32 central differences: a few 1e-3 relative; cell crossings allow rare outliers
    assert np.median(rel) < 5e-3 and np.mean(rel < 0.02) > 0.9, (np.median(rel), rel.max())


def test_initialisation_is_a_sphere():
    ns = _ns()
    net = SDFNetwork(TINY_HASH)
    P = np.random.default_rng(5).uniform(-1, 1, (2000, 3))
    f = np.array(net.distance(ns.Array3f(P.T.astype(np.float32))))
    err = np.abs(f - (np.linalg.norm(P, axis=1) - TINY_HASH.init_radius))
    # the seeded sphere fit is not bit-reproducible with 2 threads (atomic accumulation order,
    # amplified by Adam): mean 0.013-0.031 and max 0.052-0.059 over repeats on this machine
    assert err.mean() < 0.04 and err.max() < 0.1


def test_sphere_tracing_matches_analytic_sphere_and_box():
    ns = _ns()
    o, d = _rays(20000)
    O, D = ns.Array3f(o.T.astype(np.float32)), ns.Array3f(d.T.astype(np.float32))
    c, r = np.array([0.1, -0.05, 0.0]), 0.5
    res = sphere_trace(SphereSDF(tuple(c), r), O, D)
    hit, t = np.array(res.hit), np.array(res.t)
    oc = o - c
    b = (oc * d).sum(1)
    disc = b * b - ((oc * oc).sum(1) - r * r)
    hit_ref = disc > 0
    t_ref = -b - np.sqrt(np.maximum(disc, 0))
    assert np.mean(hit == hit_ref) > 0.9995
    assert np.abs(t - t_ref)[hit & hit_ref].max() < 1e-4

    half = np.array([0.3, 0.4, 0.5])
    res = sphere_trace(BoxSDF(tuple(half)), O, D)
    hit, t = np.array(res.hit), np.array(res.t)
    t1, t2 = (-half - o) / d, (half - o) / d
    tmin, tmax = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
    hit_ref = tmax > tmin
    assert np.mean(hit == hit_ref) > 0.999  # disagreements only on edges
    assert np.abs(t - tmin)[hit & hit_ref].max() < 1e-4


@pytest.mark.parametrize("mode", ["iterates", "samples"])
def test_min_sdf_point_on_misses(mode):
    """Rays that miss return the point of minimal SDF along them (for the mask loss).

    ``samples`` (IDR's uniform search) is exact to the sample spacing. ``iterates`` (the
    tracer's own points, the default) errs by O(f*^2): sphere-tracing steps shrink near the
    closest approach. That is what the mask loss sigmoid(-alpha f) needs, since only rays
    with f* of order 1 / alpha feel it."""
    ns = _ns()
    o, d = _rays(2000, spread=0.95)
    sph = SphereSDF((0.0, 0.0, 0.0), 0.3)
    res = sphere_trace(sph, ns.Array3f(o.T.astype(np.float32)), ns.Array3f(d.T.astype(np.float32)),
                       TraceConfig(n_samples=128, min_sdf=mode), with_min_sdf=True)
    miss = ~np.array(res.hit) & np.array(res.in_sphere)
    assert miss.sum() > 500
    x = np.array(res.x).T[miss]
    # analytic closest approach of each missing ray to the centre (inside the unit sphere)
    t_star = -(o[miss] * d[miss]).sum(1)
    p_star = o[miss] + t_star[:, None] * d[miss]
    f_star = np.linalg.norm(p_star, axis=1) - 0.3
    f_found = np.linalg.norm(x, axis=1) - 0.3
    assert np.all(f_found >= f_star - 1e-5)
    if mode == "samples":
        chord = 2.0 / 127  # sample spacing bound along the chord
        assert np.all(f_found - f_star < chord)
    else:
        assert np.all(f_found - f_star < 2.0 * f_star**2 + 1e-4)
        near = f_star < 0.01  # the rays a mask loss with alpha >= 100 acts on
        assert near.sum() > 5 and np.all(f_found[near] - f_star[near] < 2e-4)


def _analytic_hits(o, d, c, r):
    oc = o - c
    b = (oc * d).sum(1)
    disc = b * b - ((oc * oc).sum(1) - r * r)
    t = -b - np.sqrt(disc)
    return o + t[:, None] * d


def test_implicit_hit_point_gradients_match_finite_differences():
    """d x / d (radius, centre, camera position) of IDR's differentiable hit point equals the
    derivative of the exact ray-sphere intersection."""
    import drjit as dr

    from invrender.render.idr import implicit_hit_point

    ns = _ns()
    c0, r0 = np.array([0.1, -0.05, 0.02]), 0.5
    o, d = _rays(800, spread=0.3)
    oc = o - c0
    b = (oc * d).sum(1)
    keep = b * b - ((oc * oc).sum(1) - r0 * r0) > 0.05  # rays well inside the silhouette
    o, d = o[keep], d[keep]
    w = np.random.default_rng(2).normal(size=(len(o), 3))

    def objective(c, r, origin):
        return float((_analytic_hits(origin, d, c, r) * w).sum())

    sph = SphereSDF(tuple(c0), r0)
    cam = ns.Array3f(*[float(v) for v in o[0]])
    dr.enable_grad(sph.radius, sph.center, cam)
    O = ns.Array3f(cam[0] + dr.zeros(ns.Float, len(o)), cam[1] + dr.zeros(ns.Float, len(o)), cam[2] + dr.zeros(ns.Float, len(o)))
    D = ns.Array3f(d.T.astype(np.float32))
    tr = sphere_trace(sph, O, D)
    assert np.array(tr.hit).all()
    x, _ = implicit_hit_point(sph, O, D, tr.t)
    Wd = ns.Array3f(w.T.astype(np.float32))
    dr.backward(dr.sum(dr.dot(x, Wd)))
    g_r = float(np.array(dr.grad(sph.radius)).ravel()[0])
    g_c = np.array(dr.grad(sph.center)).ravel()
    g_o = np.array(dr.grad(cam)).ravel()
    h = 1e-4
    fd_r = (objective(c0, r0 + h, o) - objective(c0, r0 - h, o)) / (2 * h)
    fd_c = np.array([(objective(c0 + h * e, r0, o) - objective(c0 - h * e, r0, o)) / (2 * h) for e in np.eye(3)])
    fd_o = np.array([(objective(c0, r0, o + h * e) - objective(c0, r0, o - h * e)) / (2 * h) for e in np.eye(3)])
    assert g_r == pytest.approx(fd_r, rel=2e-3)
    assert np.allclose(g_c, fd_c, rtol=2e-3, atol=1e-2)
    assert np.allclose(g_o, fd_o, rtol=2e-3, atol=1e-2)
    # with the hit point detached, the gradient would be zero: the implicit term is what carries it
    assert abs(g_r) > 1.0


def test_rendered_colour_gradient_matches_finite_differences():
    """Colour through render_rays (trace + implicit point + normal + shading) is differentiable
    in the SDF parameters; compare with re-rendering at +-h."""
    import drjit as dr

    from invrender.render.idr import render_rays

    ns = _ns()
    o, d = _rays(400, seed=4, spread=0.25)
    c0, r0 = np.array([0.05, 0.0, -0.03]), 0.5
    oc = o - c0
    b = (oc * d).sum(1)
    keep = b * b - ((oc * oc).sum(1) - r0 * r0) > 0.05
    o, d = o[keep], d[keep]
    light = [float(v) for v in np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])]

    def shade(x, n, v, z):
        lam = dr.maximum(dr.dot(n, ns.Array3f(*light)), 0.0)
        tex = 1.0 + 0.3 * dr.sin(4.0 * x[0]) * dr.cos(3.0 * x[1])
        return ns.Array3f(lam * tex, lam, tex)

    def render(r, c, grad=False):
        sph = SphereSDF(tuple(c), r)
        if grad:
            dr.enable_grad(sph.radius, sph.center)
        out = render_rays(sph, shade, ns.Array3f(o.T.astype(np.float32)), ns.Array3f(d.T.astype(np.float32)))
        assert np.array(out.hit).all()
        total = dr.sum(out.rgb_hit[0] + 2.0 * out.rgb_hit[1] + 0.5 * out.rgb_hit[2])
        return sph, total

    sph, total = render(r0, c0, grad=True)
    dr.backward(total)
    g_r = float(np.array(dr.grad(sph.radius)).ravel()[0])
    g_c = np.array(dr.grad(sph.center)).ravel()
    h = 2e-4
    val = lambda r, c: float(np.array(render(r, c)[1]).ravel()[0])
    fd_r = (val(r0 + h, c0) - val(r0 - h, c0)) / (2 * h)
    fd_c = np.array([(val(r0, c0 + h * e) - val(r0, c0 - h * e)) / (2 * h) for e in np.eye(3)])
    assert g_r == pytest.approx(fd_r, rel=1e-2)
    assert np.allclose(g_c, fd_c, rtol=1e-2, atol=0.05 * np.abs(fd_c).max())


def test_mesh_extraction_of_analytic_sphere():
    from invrender.geometry.mesh import extract_mesh, network_numpy_sdf

    verts, faces = extract_mesh(network_numpy_sdf(SphereSDF((0.1, 0.0, -0.1), 0.6)), 96, bound=1.0)
    r = np.linalg.norm(verts - [0.1, 0.0, -0.1], axis=1)
    assert np.abs(r - 0.6).max() < 2e-3
    import trimesh

    m = trimesh.Trimesh(verts, faces)
    assert m.is_watertight and m.volume == pytest.approx(4 / 3 * np.pi * 0.6**3, rel=0.01)


def test_adam_drops_non_finite_gradient_entries():
    """A NaN or inf gradient entry leaves its parameter and moments as a zero gradient would
    (one 0/0 in a rare batch used to turn a network to NaN for good); the finite entries and
    the tensors step as usual."""
    import drjit as dr

    from invrender.nn import Adam
    from invrender.variant import jit

    ns = jit()
    opt = Adam({"a": ns.Float([1.0, 2.0, 3.0]), "t": ns.TensorXf(ns.Float([1.0, -1.0, 0.5, 2.0]), (2, 2))}, lr=0.1)
    a, t = opt.params["a"], opt.params["t"]
    dr.backward(dr.sum(dr.sqrt(a - 2.0)) + dr.sum(t * t))  # d/da: NaN at 1, inf at 2, 0.5 at 3
    g = np.array(dr.grad(a))
    assert np.isnan(g[0]) and np.isinf(g[1])
    opt.step()
    np.testing.assert_allclose(np.array(opt.params["a"]), [1.0, 2.0, 2.9], atol=1e-6)
    np.testing.assert_allclose(np.array(opt.m["a"]), [0.0, 0.0, 0.05], atol=1e-7)
    np.testing.assert_allclose(np.array(opt.v["a"]), [0.0, 0.0, 0.00025], atol=1e-9)
    # the tensor: every entry moves against its gradient's sign by the first step's lr
    np.testing.assert_allclose(np.array(opt.params["t"]).ravel(), [0.9, -0.9, 0.4, 1.9], atol=1e-6)
    # its state reloads; a state of other sizes (another model, another view count) is an error
    from invrender.errors import InvRenderError

    state = opt.state_numpy()
    opt.load_numpy(state)
    np.testing.assert_allclose(np.array(opt.params["a"]), [1.0, 2.0, 2.9], atol=1e-6)
    bad = {**state, "param/a": np.zeros(4, np.float32)}
    with pytest.raises(InvRenderError, match="'a' has 4 values, the model's 3"):
        opt.load_numpy(bad)


def test_udiv_is_exact():
    """nn.udiv (float estimate + one correction) equals integer division, including lanes
    next to multiples of the divisor and divisors that make the float reciprocal inexact."""
    import drjit as dr

    from invrender.nn import udiv

    ns = jit()
    rng = np.random.default_rng(0)
    for n in (1, 3, 7, 1000, 16384, 23031, 65537, 1_000_003):
        k = np.concatenate([np.arange(0, 4 * n, max(1, n // 7)), np.arange(n * 64 - 5, n * 64 + 5),
                            rng.integers(0, min(2**31 - 1, n * 4_000_000), 5000)]).astype(np.uint32)
        q = np.array(udiv(ns.UInt32(k), n))
        np.testing.assert_array_equal(q, k // n, err_msg=f"n={n}")
    assert dr.width(udiv(dr.arange(ns.UInt32, 10), 3)) == 10


@pytest.mark.parametrize("grown_px", [-0.6, 0.0, 0.25, 1.0])
def test_outline_offset_reads_how_far_a_render_lies_outside_the_mask(grown_px):
    """A disc rendered with exact coverage (16 x 16 samples a pixel), grown by *grown_px*
    against the mask of the disc itself (coverage >= 0.5), reads that growth in pixels."""
    from invrender.metrics import outline_offset_px

    n, s = 96, 16
    f = (np.arange(n * s) + 0.5) / s
    yy, xx = np.meshgrid(f, f, indexing="ij")
    centre, radius = (47.3, 49.1), 21.7

    def coverage(r):
        inside = (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= r * r
        return inside.reshape(n, s, n, s).mean(axis=(1, 3))

    mask = coverage(radius) >= 0.5
    assert outline_offset_px(coverage(radius + grown_px), mask) == pytest.approx(grown_px, abs=0.05)


def test_deepest_point_of_rays_that_enter_the_surface():
    """The mask loss's point on a ray that hits outside the mask (``mask_hit_point =
    "deepest"``) is the ray's minimal SDF beyond the hit: the closest approach to a sphere's
    centre, found to within the refined spacing, also on rays that enter so shallowly that
    every coarse sample lies outside."""
    import types

    from invrender.optim.trainer import DEEPEST_REFINE_SAMPLES, _deepest_t

    ns = _ns()
    o, d = _rays(3000, spread=0.4)
    sph = SphereSDF((0.0, 0.0, 0.0), 0.3)
    cfg = TraceConfig(n_samples=16)  # coarse spacing up to 2 / 15 = 0.13
    O, D = ns.Array3f(o.T.astype(np.float32)), ns.Array3f(d.T.astype(np.float32))
    tr = sphere_trace(sph, O, D, cfg)
    hit = np.array(tr.hit)
    assert hit.sum() > 500
    outside = ns.Bool(np.zeros(len(o), bool))  # every ray outside the mask
    t = np.array(_deepest_t(sph, types.SimpleNamespace(hit=tr.hit, t=tr.t), outside, O, D, cfg))
    t_star = -(o * d).sum(1)
    f_star = np.linalg.norm(o + t_star[:, None] * d, axis=1) - 0.3
    f_found = np.linalg.norm(o + t[:, None] * d, axis=1) - 0.3
    assert np.all(f_found[hit] >= f_star[hit] - 1e-5)
    # f along the ray is within h^2 / (2 R') of its minimum at distance h from it; h is the
    # refined spacing 2 x coarse / refine samples
    h = 2 * (2.0 / 15) / DEEPEST_REFINE_SAMPLES
    assert np.all(f_found[hit] - f_star[hit] < h * h / (2 * 0.3) * 2 + 1e-5)
    shallow = hit & (f_star > -0.002)  # chord < 0.07: often no coarse sample inside
    assert shallow.sum() >= 3 and np.all(f_found[shallow] < 0)
    # rays that miss keep their t
    assert np.allclose(t[~hit], np.array(tr.t)[~hit])


def test_mask_loss_pulls_rays_that_enter_the_surface_as_hard_as_rays_that_miss_it():
    """With ``mask_hit_point = "deepest"`` a ray that enters a sphere by delta outside the mask
    pulls the radius in as hard as a ray that misses it by delta inside the mask pulls it
    out; at the hit point (IDR, ``"surface"``) the first pull is half the second."""
    import types

    import drjit as dr

    from invrender.optim.trainer import geometry_losses

    ns = _ns()
    r0, delta, alpha = 0.3, 0.004, 1600.0
    # two rays along -z at distance r0 -/+ delta from the axis: one enters, one misses
    o = np.array([[r0 - delta, 0.0, 2.0], [r0 + delta, 0.0, 2.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    grads = {}
    for mode in ("surface", "deepest"):
        for which in (0, 1):
            sph = SphereSDF((0.0, 0.0, 0.0), r0)
            dr.enable_grad(sph.radius)
            O, D = ns.Array3f(o[which:which + 1].T.astype(np.float32)), ns.Array3f(d[which:which + 1].T.astype(np.float32))
            tr = sphere_trace(sph, O, D, TraceConfig(), with_min_sdf=True)
            assert bool(np.array(tr.hit)[0]) == (which == 0)
            res = types.SimpleNamespace(hit=tr.hit, t=tr.t, in_sphere=tr.in_sphere, x_hit=tr.x,
                                        hit_index=dr.compress(tr.hit))
            gt_mask = ns.Bool(np.array([which == 1]))  # the entering ray lies outside the mask
            l_mask, _ = geometry_losses(sph, res, gt_mask, alpha, 1, 16, np.random.default_rng(0), O, D, mode)
            dr.backward(l_mask)
            grads[mode, which] = float(np.array(dr.grad(sph.radius)).ravel()[0])
    for mode in ("surface", "deepest"):
        assert grads[mode, 0] > 0 and grads[mode, 1] < 0  # descent shrinks, resp. grows, the sphere
    assert grads["deepest", 0] == pytest.approx(-grads["deepest", 1], rel=0.02)
    assert grads["surface", 0] == pytest.approx(-0.5 * grads["surface", 1], rel=0.02)
