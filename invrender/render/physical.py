"""The physical appearance model: SVBRDF network + SG environment light, shaded in closed
form (:mod:`invrender.render.sg_shading`). It has the neural renderer's call signature, so
:func:`invrender.render.idr.render_rays` renders with either."""

from __future__ import annotations

from ..appearance.svbrdf import SVBRDFNetwork
from ..light.sg import TrainableSGLight
from ..variant import jit
from .sg_shading import SGShading, shade_sg
from .visibility import lobe_visibility, trace_visibility


def linear_to_srgb_dr(x):
    """sRGB encoding (IEC 61966-2-1) of linear values, Dr.Jit, clipped to [0, 1]; the same
    curve colour-science applies at image I/O."""
    import drjit as dr

    x = dr.clip(x, 0.0, 1.0)
    return dr.select(x <= 0.0031308, 12.92 * x, 1.055 * dr.power(dr.maximum(x, 1e-8), 1.0 / 2.4) - 0.055)


class PhysicalRenderer:
    """``renderer(x, normal, view_dir, z)`` -> sRGB colour of the SVBRDF under the SG light;
    :meth:`shade` gives the linear components and the BRDF parameters.

    Shadows: ``visibility_source(x, normal, hit_index) -> Float [N * M]`` gives the
    visibility samples of :mod:`invrender.render.visibility` for the shaded points (traced on
    the fly, or looked up in a precomputed table by the batch's ``hit_index``); ``None``
    shades without shadows."""

    uses_hit_index = True

    def __init__(self, svbrdf: SVBRDFNetwork, light: TrainableSGLight, visibility_cfg=None, visibility_source=None,
                 specular_model: str = "sg_product"):
        self.svbrdf = svbrdf
        self.light = light
        self.visibility_cfg = visibility_cfg
        self.visibility_source = visibility_source
        self.specular_model = specular_model
        """:func:`~invrender.render.sg_shading.shade_sg`'s ``specular_model``."""

    def params(self) -> dict:
        return {**{f"svbrdf/{k}": v for k, v in self.svbrdf.params().items()},
                **{f"light/{k}": v for k, v in self.light.params().items()}}

    def load_params(self, p: dict) -> None:
        def part(prefix):
            return {k[len(prefix):]: v for k, v in p.items() if k.startswith(prefix)}

        self.svbrdf.load_params(part("svbrdf/"))
        self.light.load_params(part("light/"))

    def shade(self, x, normal, view_dir, feature, hit_index=None) -> tuple[SGShading, object]:
        """Linear radiance towards the camera (``view_dir`` points from the camera to x)."""
        p = self.svbrdf(x, feature)
        light = self.light.light()
        vis = None
        if self.visibility_source is not None:
            samples = self.visibility_source(x, normal, hit_index)
            vis = lobe_visibility(light, normal, samples, self.visibility_cfg)
        return shade_sg(light, p, normal, -view_dir, self.svbrdf.cfg.specular, visibility=vis,
                        specular_model=self.specular_model), p

    def __call__(self, x, normal, view_dir, feature, hit_index=None):
        jit()
        sh, _ = self.shade(x, normal, view_dir, feature, hit_index)
        return linear_to_srgb_dr(sh.total)


def traced_visibility(sdf, cfg):
    """A ``visibility_source`` that traces shadow rays against *sdf* for every shaded point."""

    def source(x, normal, hit_index):
        return trace_visibility(sdf, x, normal, cfg)

    return source


class TransferredSVBRDF:
    """A's SVBRDF network evaluated at the projection of x onto A's surface."""

    def __init__(self, sdf_a, svbrdf_a, projections: int = 2):
        self.sdf_a = sdf_a
        self.svbrdf_a = svbrdf_a
        self.cfg = svbrdf_a.cfg
        self.projections = projections

    def params(self) -> dict:
        return self.svbrdf_a.params()

    def load_params(self, p: dict) -> None:
        self.svbrdf_a.load_params(p)

    def project(self, x):
        import drjit as dr

        with dr.suspend_grad():
            for _ in range(self.projections):
                s = self.sdf_a(x, with_gradient=True)
                g = s.gradient
                x = x - s.distance * g / dr.maximum(dr.squared_norm(g), 1e-8)
        return x

    def __call__(self, x, feature=None):
        x_a = self.project(x)
        return self.svbrdf_a(x_a, self.sdf_a(x_a, with_gradient=False, with_feature=True).feature)
