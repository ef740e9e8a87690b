"""Volume rendering of the neural SDF (NeuS, Wang et al. 2021), for the start of a geometry fit.

Sphere tracing renders the first surface a ray meets, and that surface gets no photometric
gradient towards a surface behind it: a fit that closes a concavity early (the visual hull
of the silhouettes, a lid over a bowl's opening) keeps it closed. Here each ray instead
composites the colour of every sample along it, with NeuS's opacity of the SDF's sections,

    alpha_k = max(0, (Phi_s(f_k^-) - Phi_s(f_k^+)) / Phi_s(f_k^-)),   Phi_s(f) = sigmoid(s f),

where f_k^-/+ are the SDF at the section's ends, extrapolated from its midpoint with the
directional derivative (NeuS's estimate; only surfaces the ray enters are opaque). A lid then
passes light while the sharpness s is low, so the colour of what lies under it pulls the
surface down. ``s`` is scheduled by the caller (low to high), not learnt.

Samples are stratified between the ray's entry into and exit from the bounding sphere, and
stored sample-major (index ``k * N + r``), so that the transmittance is a running sum over
the ``S`` sample slices: the kernel's shape depends on ``N`` and ``S`` alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.trace import ray_sphere
from ..variant import jit


@dataclass
class VolumeBatch:
    """What :func:`render_rays_volume` returns for N rays of S samples (all differentiable)."""

    rgb: object
    """Array3f [N]: composited colour, sum_k w_k c_k (no background: add one as (1 - opacity) c_bg)."""
    opacity: object
    """Float [N]: sum_k w_k, the ray's accumulated opacity, in [0, 1]."""
    depth: object
    """Float [N]: sum_k w_k t_k (expected distance, unnormalised: divide by the opacity)."""
    gradient: object
    """Array3f [S * N]: the SDF's gradient at every sample (for the eikonal loss)."""
    in_sphere: object
    """Bool [N]: the ray meets the bounding sphere (others have opacity 0)."""


def stratified_t(n_rays: int, n_samples: int, rng: np.random.Generator | None) -> np.ndarray:
    """[S, N] fractions in (0, 1): sample k of ray r at (k + u) / S, u uniform (0.5 without *rng*)."""
    u = rng.random((n_samples, n_rays)) if rng is not None else np.full((n_samples, n_rays), 0.5)
    return ((np.arange(n_samples)[:, None] + u) / n_samples).astype(np.float32)


def render_rays_volume(sdf, renderer, o, d, sharpness, n_samples: int, bound_radius: float = 1.0,
                       rng: np.random.Generator | None = None, view_inputs: bool = True) -> VolumeBatch:
    """Composite ``renderer(x, n, d, z)`` along rays ``o + t d`` (unit *d*, normalised coordinates).

    ``sharpness``: s of the logistic density (an opaque Float scalar, or a float);
    ``n_samples``: S, samples per ray inside the sphere of *bound_radius*; ``rng`` jitters
    them (None: section midpoints, deterministic); ``view_inputs`` False gives the renderer a zero
    view direction (view-independent colour). The rays are detached: no camera gradient."""
    import drjit as dr

    ns = jit()
    o, d = dr.detach(ns.Array3f(o)), dr.detach(ns.Array3f(d))
    n = dr.width(o)
    in_sphere, t_near, t_far = ray_sphere(o, d, bound_radius)
    t_far = dr.select(in_sphere, t_far, t_near)  # rays that miss: zero-length interval
    step = (t_far - t_near) / float(n_samples)  # Float [N]
    ray = dr.arange(ns.UInt32, n_samples * n) % n
    frac = ns.Float(stratified_t(n, n_samples, rng).ravel())  # [S * N], sample-major
    o_s, d_s = dr.gather(ns.Array3f, o, ray), dr.gather(ns.Array3f, d, ray)
    t_s = dr.gather(ns.Float, t_near, ray) + frac * dr.gather(ns.Float, t_far - t_near, ray)
    dt_s = dr.gather(ns.Float, step, ray)
    x = o_s + t_s * d_s
    s = sdf(x, with_gradient=True, with_feature=True)
    normal = s.gradient / dr.maximum(dr.norm(s.gradient), 1e-8)
    rgb = renderer(x, normal, d_s if view_inputs else dr.zeros(ns.Array3f, dr.width(x)), s.feature)
    # NeuS: section ends from the midpoint and the directional derivative, entering surfaces only
    cos = dr.minimum(dr.dot(s.gradient, d_s), 0.0)
    f_prev = s.distance - cos * dt_s * 0.5
    f_next = s.distance + cos * dt_s * 0.5
    c_prev = dr.rcp(1.0 + dr.exp(-sharpness * f_prev))
    c_next = dr.rcp(1.0 + dr.exp(-sharpness * f_next))
    alpha = dr.clip((c_prev - c_next + 1e-5) / (c_prev + 1e-5), 0.0, 1.0)
    log_keep = dr.log(dr.maximum(1.0 - alpha, 1e-7))
    # front to back: transmittance exp(sum of the slices before), weight T_k alpha_k
    idx = dr.arange(ns.UInt32, n)
    log_t = dr.zeros(ns.Float, n)
    out_rgb = dr.zeros(ns.Array3f, n)
    out_a = dr.zeros(ns.Float, n)
    out_depth = dr.zeros(ns.Float, n)
    for k in range(n_samples):
        sl = idx + k * n
        a_k = dr.gather(ns.Float, alpha, sl)
        w_k = dr.exp(log_t) * a_k
        out_rgb += w_k * dr.gather(ns.Array3f, rgb, sl)
        out_a += w_k
        out_depth += w_k * dr.gather(ns.Float, t_s, sl)
        log_t += dr.gather(ns.Float, log_keep, sl)
    inside = dr.select(in_sphere, 1.0, 0.0)
    return VolumeBatch(rgb=out_rgb * inside, opacity=out_a * inside, depth=out_depth * inside,
                       gradient=s.gradient, in_sphere=in_sphere)
