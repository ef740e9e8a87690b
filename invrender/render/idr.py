"""IDR-style differentiable rendering of a neural SDF (the core shared by the trainer and the
Mitsuba integrator).

Per ray: sphere-trace without gradients (:func:`invrender.geometry.trace.sphere_trace`) to a
point ``x0 = o + t0 d``; then re-attach gradients with IDR's first-order implicit
differentiation of the hit point,

    x(theta) = x0 - d (f(x0; theta) - f(x0; theta0)) / (grad f(x0; theta0) . d),

whose value is ``x0`` and whose derivative is that of the true intersection to first order, so
gradients reach the SDF parameters *and* the cameras (``o``, ``d`` are differentiable). The
normal is ``grad f / |grad f|`` at ``x``, and the appearance model shades ``x``.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..geometry.trace import TraceConfig, sphere_trace
from ..variant import jit


@dataclass
class RayBatchOutput:
    """What :func:`render_rays` returns. Arrays over the hits are compacted (``hit_index``);
    when no ray hits they are empty (width 0) and the appearance model was not called
    (:func:`require_hits` turns that into an error where a batch must hit)."""

    hit: object
    """Bool [N]: the SDF was hit."""
    hit_index: object
    """UInt32 [H]: indices of the hit rays."""
    rgb_hit: object
    """Array3f [H]: colour of the hit rays (differentiable)."""
    normal_hit: object
    """Array3f [H]: unit normals at the hits (differentiable)."""
    x_hit: object
    """Array3f [H]: differentiable hit points (normalised coordinates)."""
    t: object
    """Float [N]: hit distance, or distance of the minimal-SDF point for misses (detached)."""
    x_trace: object
    """Array3f [N]: traced hit point, or minimal-SDF point on a miss (detached; searched
    only with ``with_min_sdf``, else the tracer's best point)."""
    in_sphere: object
    """Bool [N]: the ray meets the bounding sphere."""


def implicit_hit_point(sdf, o, d, t0):
    """IDR's differentiable surface point for rays hitting at (detached) distance ``t0``.

    Returns (x, sample at x0): ``x`` carries the gradients w.r.t. the SDF parameters and the
    ray (camera); its value equals ``o + t0 d``."""
    import drjit as dr

    x0 = o + dr.detach(t0) * d
    s0 = sdf(x0, with_gradient=True)
    f0 = dr.detach(s0.distance)
    g0 = dr.detach(s0.gradient)
    denom = dr.dot(g0, dr.detach(d))
    denom = dr.select(dr.abs(denom) < 1e-4, dr.select(denom < 0, -1e-4, 1e-4), denom)  # grazing rays
    x = x0 - d * ((s0.distance - f0) / denom)
    return x, s0


def render_rays(sdf, renderer, o, d, trace_cfg: TraceConfig | None = None, with_min_sdf: bool = False) -> RayBatchOutput:
    """Render rays (Array3f origin / unit direction, normalised coordinates, may carry
    gradients) with the SDF and an appearance model ``renderer(x, n, view_dir, z)``.
    ``with_min_sdf``: search the minimal-SDF point of missing rays (``t``, ``x_trace``) as the
    trace config says, for a mask loss (see :func:`~invrender.geometry.trace.sphere_trace`)."""
    import drjit as dr

    ns = jit()
    o, d = ns.Array3f(o), ns.Array3f(d)  # also accepts Mitsuba's Point3f / Vector3f
    tr = sphere_trace(sdf, dr.detach(o), dr.detach(d), trace_cfg, with_min_sdf=with_min_sdf)
    idx = dr.compress(tr.hit)
    if dr.width(idx) == 0:  # no hit: the networks take no empty arrays, so nothing is shaded
        empty = dr.zeros(ns.Array3f, 0)
        return RayBatchOutput(hit=tr.hit, hit_index=idx, rgb_hit=empty, normal_hit=empty, x_hit=empty,
                              t=tr.t, x_trace=tr.x, in_sphere=tr.in_sphere)
    o_h = dr.gather(ns.Array3f, o, idx)
    d_h = dr.gather(ns.Array3f, d, idx)
    t_h = dr.gather(ns.Float, tr.t, idx)
    x, _ = implicit_hit_point(sdf, o_h, d_h, t_h)
    s = sdf(x, with_gradient=True, with_feature=True)
    normal = s.gradient / dr.maximum(dr.norm(s.gradient), 1e-8)
    if getattr(renderer, "uses_hit_index", False):  # e.g. per-ray precomputed visibility
        rgb = renderer(x, normal, d_h, s.feature, hit_index=idx)
    else:
        rgb = renderer(x, normal, d_h, s.feature)
    return RayBatchOutput(hit=tr.hit, hit_index=idx, rgb_hit=rgb, normal_hit=normal, x_hit=x,
                          t=tr.t, x_trace=tr.x, in_sphere=tr.in_sphere)


def require_hits(res: RayBatchOutput) -> RayBatchOutput:
    """*res*, or :class:`~invrender.errors.NoSurfaceHit` when none of its rays hits: for a
    training batch, whose losses need hits (a chunk of a rendered image may well have none)."""
    import drjit as dr

    if dr.width(res.hit_index) == 0:
        from ..errors import NoSurfaceHit

        raise NoSurfaceHit(f"none of the {dr.width(res.hit)} rays hits the SDF's surface")
    return res


def scatter_hits(values_hit, hit_index, n: int, background: float = 0.0):
    """Expand compacted per-hit Array3f values to all N rays (background elsewhere)."""
    import drjit as dr

    ns = jit()
    out = dr.full(ns.Array3f, background, n)
    if dr.width(hit_index):
        dr.scatter(out, values_hit, hit_index)
    return out
