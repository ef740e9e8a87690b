"""Visibility of the environment from surface points: shadow rays traced against the SDF.

Per point, ``M`` fixed directions (a Fibonacci sphere; those below the point's horizon are
occluded by definition and not traced) are traced with the sphere tracer. A light lobe's
visibility is the lobe- and cosine-weighted mean of those samples:

    V_k(x) = sum_j G_k(d_j) max(n . d_j, 0) V(x, d_j) / sum_j G_k(d_j) max(n . d_j, 0)

which multiplies the lobe's closed-form contribution in :func:`invrender.render.sg_shading.shade_sg`.
The samples are precomputed once per training pixel when the geometry is frozen (the
material stage) and traced on the fly for renders, the choice InvRender makes
(precomputed visibility) at the cost of ``M`` shadow rays per point.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..geometry.trace import TraceConfig, sphere_trace
from ..light.sg import SGLight, fibonacci_sphere
from ..variant import jit


@dataclass
class VisibilityConfig:
    """Shadow rays (the ``visibility`` table of the material stage)."""

    directions: int = 64
    """Directions ``M`` over the whole sphere; those above a point's horizon (about half) are
    traced from it. 32 until 2026-12-18: on the default scene the lobe visibility from 32
    left the true geometry, material and light 50 % further from the photos than the noise
    (sRGB L1 0.029 against 0.019), 64 0.025, 128 0.024, 512 0.023
    (``scripts/model_error_budget.py``, docs/benchmarks.md)."""
    offset: float = 0.01
    """Shadow rays start this far off the surface along the normal (normalised units)."""
    max_steps: int = 32
    """Sphere-tracing iterations of a shadow ray from each end."""
    samples: int = 16
    """Uniform samples for shadow rays that do not converge."""


def visibility_directions(cfg: VisibilityConfig) -> np.ndarray:
    """The ``[M, 3]`` sample directions (world frame)."""
    return fibonacci_sphere(cfg.directions)


def trace_visibility(sdf, x, normal, cfg: VisibilityConfig, chunk: int = 1 << 17):
    """Visibility samples ``Float [N * M]`` (point-major) at points ``x`` with ``normal``
    (Array3f ``[N]``): 1 where the direction is above the horizon and its shadow ray leaves
    the bounding sphere, else 0. Not differentiable."""
    import drjit as dr

    ns = jit()
    dirs = visibility_directions(cfg)
    m = len(dirs)
    x, normal = dr.detach(x), dr.detach(normal)
    n = dr.width(x)
    trace_cfg = dataclasses.replace(TraceConfig(), max_steps=cfg.max_steps, n_samples=cfg.samples)
    out = []
    with dr.suspend_grad():
        d_all = ns.Array3f(dirs.T.astype(np.float32))
        for s in range(0, n * m, chunk):
            elem = dr.arange(ns.UInt32, s, min(s + chunk, n * m))
            pt, j = elem // m, elem % m
            p = dr.gather(ns.Array3f, x, pt)
            nn = dr.gather(ns.Array3f, normal, pt)
            d = dr.gather(ns.Array3f, d_all, j)
            above = dr.dot(nn, d) > 0.0
            idx = dr.compress(above)
            vis = dr.zeros(ns.Float, dr.width(elem))
            if dr.width(idx):
                o_a = dr.gather(ns.Array3f, p + cfg.offset * nn, idx)
                d_a = dr.gather(ns.Array3f, d, idx)
                tr = sphere_trace(sdf, o_a, d_a, trace_cfg)
                dr.scatter(vis, dr.select(tr.hit, 0.0, 1.0), idx)
            out.append(np.array(vis, np.float32))
    return ns.Float(np.concatenate(out)) if out else dr.zeros(ns.Float, 0)


def lobe_visibility(light: SGLight, normal, samples, cfg: VisibilityConfig, lobes_at=None):
    """Per (point, lobe) visibility ``Float [N * K]`` (point-major, the layout of
    :func:`shade_sg`) from the samples ``Float [N * M]`` of :func:`trace_visibility`.
    *lobes_at*: per (point, lobe) ``(axis, sharpness)`` in place of *light*'s own, as in
    :func:`invrender.render.sg_shading.shade_sg_lobes`."""
    import drjit as dr

    ns = jit()
    dirs = visibility_directions(cfg)
    m, k = len(dirs), light.count
    n = dr.width(normal)
    elem = dr.arange(ns.UInt32, n * k * m)
    j = elem % m
    pk = elem // m  # point * K + lobe
    lobe, pt = pk % k, pk // k
    d = dr.gather(ns.Array3f, ns.Array3f(dirs.T.astype(np.float32)), j)
    nn = dr.gather(ns.Array3f, normal, pt)
    if lobes_at is None:
        sharp = dr.gather(ns.Float, dr.detach(light.sharpness), lobe)
        axis = dr.gather(ns.Array3f, dr.detach(light.axis), lobe)
    else:
        sharp = dr.gather(ns.Float, dr.detach(lobes_at[1]), pk)
        axis = dr.gather(ns.Array3f, dr.detach(lobes_at[0]), pk)
    w = dr.exp(sharp * (dr.dot(axis, d) - 1.0)) * dr.maximum(dr.dot(dr.detach(nn), d), 0.0)
    v = dr.gather(ns.Float, samples, pt * m + j)
    num = dr.block_sum(w * v, m)
    den = dr.block_sum(w, m)
    return dr.select(den > 1e-12, num / dr.maximum(den, 1e-12), 1.0)
