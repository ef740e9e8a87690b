"""``invrender_idr``: a differentiable Mitsuba integrator for scenes holding a ``neural_sdf``.

One ``sample()`` serves the primal and the adjoint passes: outside primal mode it returns
the radiance with the AD graph attached (IDR's implicit hit point, normal, neural renderer),
and Mitsuba's ``ADIntegrator.render_backward`` / ``render_forward`` propagate the film's
adjoint through it into whatever network parameters have gradients enabled; so
``mi.render`` + ``dr.backward`` work as with Mitsuba's own integrators.

Per ray it sphere-traces the SDF (in the run's normalised frame) and intersects the rest of
the scene with ``scene.ray_intersect`` (skipping the SDF's own proxy mesh), and keeps the
nearer hit. The SDF is shaded by the fitted neural renderer (sRGB output converted to linear);
other shapes show their BSDF's diffuse reflectance, unlit (physically based shading of the
reconstructed asset is the job of the SVBRDF/SG-light integrator). The background is black.
"""

from __future__ import annotations

from ..render.idr import render_rays, scatter_hits

_REGISTERED = False


def _srgb_to_linear(x):
    import drjit as dr

    return dr.select(x <= 0.04045, x / 12.92, dr.power((x + 0.055) / 1.055, 2.4))


def register() -> None:
    """Register ``invrender_idr`` (and ``neural_sdf``) with Mitsuba; idempotent."""
    global _REGISTERED
    if _REGISTERED:
        return
    from ..variant import set_variant
    from .shape import find_neural_sdf, register as register_shape

    mi = set_variant()
    register_shape()
    import drjit as dr

    class IDRIntegrator(mi.ad.integrators.common.ADIntegrator):
        def __init__(self, props):
            super().__init__(props)
            self.max_skips = int(props["max_proxy_skips"]) if "max_proxy_skips" in props else 4

        def _other_geometry(self, scene, proxy, ray, active):
            """First intersection with anything but the proxy mesh (re-launching past it)."""
            r = mi.Ray3f(ray)
            t_acc = mi.Float(0.0)
            si = scene.ray_intersect(r, active)
            for _ in range(self.max_skips):
                on_proxy = si.is_valid() & (mi.ShapePtr(si.shape) == mi.ShapePtr(proxy)) if proxy is not None else mi.Bool(False)
                if not dr.any(on_proxy):
                    break
                t_acc = dr.select(on_proxy, t_acc + si.t + 1e-4, t_acc)
                r = mi.Ray3f(dr.select(on_proxy, si.p + 1e-4 * r.d, r.o), r.d)
                si_next = scene.ray_intersect(r, active & on_proxy)
                si = dr.select(on_proxy, si_next, si)
            t_total = dr.select(si.is_valid(), t_acc + si.t, dr.inf)
            return si, t_total

        def sample(self, mode, scene, sampler, ray, depth=None, δL=None, δaovs=None, state_in=None,
                   active=True, **kwargs):
            primal = mode == dr.ADMode.Primal
            proxy, loaded = find_neural_sdf(scene)
            with dr.resume_grad(when=not primal):
                L = mi.Spectrum(0.0)
                valid = mi.Bool(False)
                n = dr.width(ray.o)
                active = mi.Bool(active)
                si, t_other = self._other_geometry(scene, proxy, ray, active)
                if loaded is not None:
                    c = mi.Point3f(*[float(v) for v in loaded.center])
                    o_n = (mi.Point3f(ray.o) - c) / loaded.radius
                    model = loaded.model
                    out = render_rays(model.sdf, model.renderer, o_n, mi.Vector3f(ray.d), model.cfg.trace)
                    hits = dr.width(out.hit_index) > 0  # none: the per-hit arrays are empty
                    rgb = scatter_hits(_srgb_to_linear(out.rgb_hit) if hits else out.rgb_hit, out.hit_index, n)
                    t_sdf = dr.select(out.hit, out.t * loaded.radius, dr.inf)
                    use_sdf = out.hit & (t_sdf <= t_other) & active
                    L = dr.select(use_sdf, mi.Spectrum(rgb), L)
                    valid = use_sdf
                else:
                    use_sdf = mi.Bool(False)
                other = si.is_valid() & ~use_sdf & active
                if dr.any(other):
                    bsdf = si.bsdf(ray)
                    albedo = bsdf.eval_diffuse_reflectance(si, other)
                    L = dr.select(other, albedo, L)
                    valid = valid | other
            return L, valid, [], None

    mi.register_integrator("invrender_idr", lambda props: IDRIntegrator(props))
    _REGISTERED = True
