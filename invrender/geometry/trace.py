"""Sphere tracing of an SDF inside the unit bounding sphere (pure Dr.Jit, no gradients).

IDR's safeguards, as a wavefront: every iteration evaluates the SDF only on the rays still
active (``dr.compress``), so the work follows the rays that have not converged.

1. Clip the ray to the unit sphere -> ``[t_near, t_far]``.
2. Sphere-trace from *both* ends: forward from ``t_near`` and backward from ``t_far``. A step
   that lands inside the surface (f < 0: the network is not an exact distance) is backed off
   by halving it. Converged when ``|f| < epsilon``; missed when the two ends cross.
3. Rays that neither converged nor missed after ``max_steps`` are sampled uniformly between
   the two ends; the first sign change is refined with ``secant_steps`` secant iterations.
4. For rays that miss, the point of minimal SDF along the ray is returned too: IDR's mask
   loss uses it. Always available for free: the smallest SDF value among the points the
   tracer evaluated anyway (both ends, and the fallback samples), accurate to O(f*^2) since
   sphere-tracing steps shrink near the closest approach. With ``with_min_sdf=True`` and
   ``min_sdf = "samples"`` (the trainer's default), IDR's search refines it: ``n_samples``
   uniform samples in ``[t_near, t_far]`` per missing ray. That costs two thirds of a full
   view's tracing time, so rendering skips it; fitting with the iterates alone is 1.5x
   faster but lost 0.6-0.8 dB of held-out PSNR on the default scene (docs/benchmarks.md).

The hit point is *not* differentiable here; :func:`invrender.render.idr.implicit_hit_point`
re-attaches gradients with IDR's implicit differentiation.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..nn import concat_flat, opaque_scalar, udiv
from ..variant import jit


@dataclass
class TraceConfig:
    """Sphere-tracing settings (the ``[trace]`` table of a run config)."""

    max_steps: int = 48
    """Sphere-tracing iterations from each end."""
    epsilon: float = 5e-5
    """Convergence threshold on |f| (normalised units)."""
    n_samples: int = 64
    """Uniform samples for rays that did not converge, and for the min-SDF search on misses."""
    secant_steps: int = 8
    """Secant refinement iterations after a sign change."""
    bound_radius: float = 1.0
    """Radius of the bounding sphere (normalised units)."""
    secant_delta: float = 1e-3
    """Step of the final secant refinement of each hit along its ray."""
    min_sdf: str = "samples"
    """How the minimal-SDF point of a missing ray is found when a caller asks for it (the
    trainer's mask loss): ``"samples"`` (IDR's ``n_samples`` uniform samples per missing
    ray) or ``"iterates"`` (the smallest SDF among the points the tracer evaluated; no
    extra work, lower quality fits)."""


@dataclass
class TraceResult:
    """Per ray: whether it hit, where, and (for misses) the minimal-SDF point."""

    hit: object
    """Bool [N]."""
    t: object
    """Float [N]: hit distance (rays that miss: the t of the minimal-SDF point)."""
    x: object
    """Array3f [N]: hit point, or minimal-SDF point for rays that miss inside the sphere."""
    in_sphere: object
    """Bool [N]: the ray meets the bounding sphere."""
    steps: int
    """Wavefront iterations run."""


def ray_sphere(o, d, radius: float):
    """Entry/exit distances of unit-direction rays with the sphere |x| = radius (Dr.Jit)."""
    import drjit as dr

    b = dr.dot(o, d)
    c = dr.squared_norm(o) - radius * radius
    disc = b * b - c
    hit = disc > 0
    s = dr.safe_sqrt(disc)
    t0 = dr.maximum(-b - s, 0.0)
    t1 = -b + s
    return hit & (t1 > 0), t0, t1


def sphere_trace(sdf, o, d, cfg: TraceConfig | None = None, with_min_sdf: bool = False) -> TraceResult:
    """Trace rays ``o + t d`` (Array3f, *d* unit length, normalised coordinates) against
    ``sdf.distance``. Nothing here is recorded for AD.

    ``with_min_sdf``: find the minimal-SDF point of missing rays as ``cfg.min_sdf`` says
    (for a mask loss); otherwise it is the tracer's own best point (free)."""
    import drjit as dr

    ns = jit()
    cfg = cfg or TraceConfig()
    with dr.suspend_grad():
        o = ns.Array3f(o)
        d = ns.Array3f(d)
        n = dr.width(o)
        in_sphere, t_near, t_far = ray_sphere(o, d, cfg.bound_radius)
        t_f = ns.Float(t_near)
        t_b = ns.Float(t_far)
        converged = dr.zeros(ns.Bool, n)
        missed = ~in_sphere
        # smallest SDF seen along each ray, and where (the mask loss's point on misses)
        best_f = dr.full(ns.Float, 1e10, n)
        best_t = ns.Float(t_near)
        dr.eval(t_f, t_b, converged, missed, best_f, best_t)

        active = dr.compress(~missed)
        steps = 0
        for steps in range(1, cfg.max_steps + 1):
            if dr.width(active) == 0:
                break
            oa = dr.gather(ns.Array3f, o, active)
            da = dr.gather(ns.Array3f, d, active)
            tf = dr.gather(ns.Float, t_f, active)
            tb = dr.gather(ns.Float, t_b, active)
            m = dr.width(active)
            # evaluate both ends in one batch
            front, back = oa + tf * da, oa + tb * da
            dr.eval(front, back)  # one kernel for both ends' points
            pts = ns.Array3f(*[concat_flat([front[i], back[i]]) for i in range(3)])
            dr.eval(pts)  # one kernel for the three coordinates (else one per gather from them)
            f = sdf.distance(pts)
            ff = dr.gather(ns.Float, f, dr.arange(ns.UInt32, m))
            fb = dr.gather(ns.Float, f, dr.arange(ns.UInt32, m) + opaque_scalar(ns.UInt32, m))
            conv_now = dr.abs(ff) < cfg.epsilon
            bf = dr.gather(ns.Float, best_f, active)
            back_lower = fb < ff
            f_seen = dr.select(back_lower, fb, ff)
            better = f_seen < bf
            dr.scatter(best_f, f_seen, active, better)
            dr.scatter(best_t, dr.select(back_lower, tb, tf), active, better)
            # overshoot (inside the surface, f < 0): step back by |f| / 2
            tf_next = dr.select(ff < 0, tf + 0.5 * ff, tf + ff)
            tb_next = dr.select(fb < 0, tb - 0.5 * fb, tb - fb)
            tf_next = dr.select(conv_now, tf, tf_next)
            crossed = ~conv_now & (tf_next >= tb_next)
            dr.scatter(t_f, tf_next, active)
            dr.scatter(t_b, tb_next, active)
            dr.scatter(converged, conv_now, active)
            dr.scatter(missed, crossed, active)
            dr.eval(t_f, t_b, converged, missed, best_f, best_t)
            active = dr.compress(~converged & ~missed)

        # 3. rays still undecided: uniform samples between the two ends, then secant
        undecided = dr.compress(~converged & ~missed)
        if dr.width(undecided) > 0:
            _sample_and_secant(sdf, o, d, t_f, t_b, converged, missed, undecided, cfg, best_f, best_t)

        hit = converged & in_sphere
        # 3b. one secant step along the ray on every hit: |f| < epsilon bounds the distance to
        # the surface, not the error in t, which grows as 1/|cos| on grazing rays
        hit_idx = dr.compress(hit)
        if dr.width(hit_idx) > 0:
            oh = dr.gather(ns.Array3f, o, hit_idx)
            dh = dr.gather(ns.Array3f, d, hit_idx)
            th = dr.gather(ns.Float, t_f, hit_idx)
            m = dr.width(hit_idx)
            step = cfg.secant_delta
            both = sdf.distance(ns.Array3f(*[concat_flat([oh[i] + th * dh[i], oh[i] + (th - step) * dh[i]]) for i in range(3)]))
            f1 = dr.gather(ns.Float, both, dr.arange(ns.UInt32, m))
            f2 = dr.gather(ns.Float, both, dr.arange(ns.UInt32, m) + opaque_scalar(ns.UInt32, m))
            slope = (f1 - f2) / step
            dt = dr.clip(-f1 / dr.select(slope < -1e-3, slope, -1e-3), -step, step)
            dr.scatter(t_f, th + dr.select(slope < -1e-3, dt, 0.0), hit_idx)
        # 4. minimal-SDF point on rays that miss but cross the sphere
        if cfg.min_sdf not in ("samples", "iterates"):
            from ..errors import InvRenderError

            raise InvRenderError(f"trace.min_sdf={cfg.min_sdf!r}: use 'samples' or 'iterates'")
        if with_min_sdf and cfg.min_sdf == "samples":
            miss_idx = dr.compress(~hit & in_sphere)
            if dr.width(miss_idx) > 0:
                dr.scatter(best_t, min_sdf_along(sdf, o, d, t_near, t_far, miss_idx, cfg), miss_idx)
        t_out = dr.select(hit, t_f, best_t)
        x = o + t_out * d
        dr.eval(hit, t_out, x)
        return TraceResult(hit=hit, t=t_out, x=x, in_sphere=in_sphere, steps=steps)


def _sample_points(o, d, idx, t0, t1, n_samples: int):
    """Points at n_samples uniform t in [t0, t1] on rays *idx*; sample-major layout."""
    import drjit as dr

    ns = jit()
    m = dr.width(idx)
    m_op = opaque_scalar(ns.UInt32, m)  # ray count changes every call: keep it out of the kernel
    k = dr.arange(ns.UInt32, m * n_samples)
    sample = udiv(k, m)
    ray = k - sample * m_op
    s = ns.Float(sample)
    gi = dr.gather(ns.UInt32, idx, ray)
    a = dr.gather(ns.Float, t0, ray)
    b = dr.gather(ns.Float, t1, ray)
    t = a + (b - a) * (s / max(1, n_samples - 1))
    return dr.gather(ns.Array3f, o, gi) + t * dr.gather(ns.Array3f, d, gi), t, m


def _sample_and_secant(sdf, o, d, t_f, t_b, converged, missed, idx, cfg: TraceConfig, best_f, best_t):
    """Uniform samples between the two ends of the undecided rays *idx*; secant refinement of
    the first sign change (a hit), else a miss. Updates the rays' smallest SDF seen."""
    import drjit as dr

    ns = jit()
    tf = dr.gather(ns.Float, t_f, idx)
    tb = dr.gather(ns.Float, t_b, idx)
    pts, t, m = _sample_points(o, d, idx, tf, tb, cfg.n_samples)
    f = sdf.distance(pts)
    dr.eval(f, t)
    # first sample with f < 0, scanning front to back (a Python loop over samples: cheap kernels)
    first = dr.full(ns.UInt32, cfg.n_samples, m)
    found = dr.zeros(ns.Bool, m)
    lanes = dr.arange(ns.UInt32, m)
    m_op = opaque_scalar(ns.UInt32, m)
    bf = dr.gather(ns.Float, best_f, idx)
    bt = dr.gather(ns.Float, best_t, idx)
    for s in range(cfg.n_samples):
        fs = dr.gather(ns.Float, f, lanes + s * m_op)
        newly = ~found & (fs < 0)
        first = dr.select(newly, s, first)
        found |= newly
        better = fs < bf
        bf = dr.select(better, fs, bf)
        bt = dr.select(better, dr.gather(ns.Float, t, lanes + s * m_op), bt)
    dr.scatter(best_f, bf, idx)
    dr.scatter(best_t, bt, idx)
    dr.eval(first, found, best_f, best_t)
    sel = dr.compress(found)
    if dr.width(sel) > 0:
        fi = dr.gather(ns.UInt32, first, sel)
        prev = dr.maximum(fi, 1) - 1
        t_lo = dr.gather(ns.Float, t, sel + prev * m_op)
        t_hi = dr.gather(ns.Float, t, sel + fi * m_op)
        f_lo = dr.gather(ns.Float, f, sel + prev * m_op)
        f_hi = dr.gather(ns.Float, f, sel + fi * m_op)
        rays = dr.gather(ns.UInt32, idx, sel)
        oo = dr.gather(ns.Array3f, o, rays)
        dd = dr.gather(ns.Array3f, d, rays)
        for _ in range(cfg.secant_steps):
            denom = f_lo - f_hi
            t_mid = dr.select(dr.abs(denom) > 1e-12, t_lo + f_lo * (t_hi - t_lo) / denom, 0.5 * (t_lo + t_hi))
            f_mid = sdf.distance(oo + t_mid * dd)
            pos = f_mid > 0
            t_lo = dr.select(pos, t_mid, t_lo)
            f_lo = dr.select(pos, f_mid, f_lo)
            t_hi = dr.select(pos, t_hi, t_mid)
            f_hi = dr.select(pos, f_hi, f_mid)
            dr.eval(t_lo, t_hi, f_lo, f_hi)
        denom = f_lo - f_hi
        t_fin = dr.select(dr.abs(denom) > 1e-12, t_lo + f_lo * (t_hi - t_lo) / denom, 0.5 * (t_lo + t_hi))
        dr.scatter(t_f, t_fin, rays)
        dr.scatter(converged, True, rays)
    rest = dr.compress(~found)
    if dr.width(rest) > 0:
        dr.scatter(missed, True, dr.gather(ns.UInt32, idx, rest))
    dr.eval(t_f, converged, missed)


def min_sdf_along(sdf, o, d, t_near, t_far, idx, cfg: TraceConfig, refine_samples: int = 0):
    """t of the minimal SDF sample on rays *idx* (uniform samples over [t_near, t_far], both
    full-width Float arrays). ``refine_samples`` > 0: a second pass of that many uniform
    samples within one coarse spacing either side of the coarse minimum, the lower of the two
    minima kept (a shallow dip between two coarse samples is found to a spacing /
    (refine_samples / 2))."""
    import drjit as dr

    ns = jit()
    t0 = dr.gather(ns.Float, t_near, idx)
    t1 = dr.gather(ns.Float, t_far, idx)
    best_t, best_f = _min_sample_t(sdf, o, d, idx, t0, t1, cfg.n_samples)
    if refine_samples > 0:
        h = (t1 - t0) / max(1, cfg.n_samples - 1)
        fine_t, fine_f = _min_sample_t(sdf, o, d, idx, dr.maximum(t0, best_t - h), dr.minimum(t1, best_t + h),
                                       refine_samples)
        best_t = dr.select(fine_f < best_f, fine_t, best_t)
        dr.eval(best_t)
    return best_t


def _min_sample_t(sdf, o, d, idx, t0, t1, n_samples: int):
    """(t, f) of the minimal SDF among *n_samples* uniform samples over [t0, t1] (per ray of *idx*)."""
    import drjit as dr

    ns = jit()
    pts, t, m = _sample_points(o, d, idx, t0, t1, n_samples)
    f = sdf.distance(pts)
    dr.eval(f, t)
    lanes = dr.arange(ns.UInt32, m)
    m_op = opaque_scalar(ns.UInt32, m)
    best_f = dr.full(ns.Float, 1e10, m)
    best_t = dr.gather(ns.Float, t, lanes)
    for s in range(n_samples):
        fs = dr.gather(ns.Float, f, lanes + s * m_op)
        ts = dr.gather(ns.Float, t, lanes + s * m_op)
        better = fs < best_f
        best_f = dr.select(better, fs, best_f)
        best_t = dr.select(better, ts, best_t)
    dr.eval(best_t, best_f)
    return best_t, best_f
