"""How far the SG shading's specular is from the exact lobe on a fitted run's own pixels.

Renders every view of RUN against CAPTURE with the run's physical model
(:func:`invrender.diagnose.buffers.render_buffers`), then, at every hit pixel, shades the
fitted BRDF under the fitted SG light without shadows with each ``specular_model`` of
:func:`invrender.render.sg_shading.shade_sg` and with a quadrature of the exact specular
lobe over 256 directions (:func:`invrender.render.anisotropic.specular_quadrature`, tested
against Monte Carlo of Mitsuba's principled BSDF). Prints, per model, the mean absolute
difference, the ratio of the summed specular to the quadrature's, and both by n·v and by
roughness.

    python scripts/specular_shading_error.py RUN CAPTURE
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.appearance.brdf import BRDFParams
from invrender.diagnose.buffers import load_fitted_run, render_buffers
from invrender.render.anisotropic import specular_quadrature
from invrender.render.sg_shading import SPECULAR_MODELS, shade_sg
from invrender.nn import array3f
from invrender.variant import jit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("capture")
    ap.add_argument("--samples", type=int, default=256, help="quadrature directions per pixel")
    args = ap.parse_args()

    fitted = load_fitted_run(args.run, args.capture)
    t0 = time.perf_counter()
    buf = render_buffers(fitted, quiet=True, anisotropy=False)
    print(f"run fitted with specular_model={fitted.phys.specular_model}; buffers {time.perf_counter() - t0:.0f} s")
    ns = jit()
    light = fitted.phys.light.light()
    level = fitted.phys.svbrdf.cfg.specular
    hit = np.nonzero(buf.hit)
    normal, view = array3f(buf.normal[hit].T), array3f(-buf.view_dir[hit].T)
    p = BRDFParams(array3f(buf.albedo[hit].T), ns.Float(buf.roughness[hit].astype(np.float32)),
                   ns.Float(buf.metallic[hit].astype(np.float32)))
    quad, _ = specular_quadrature(light, p, normal, view, [], 0.0, level, n_samples=args.samples)
    cos_v = np.sum(buf.normal[hit] * -buf.view_dir[hit], -1)
    rough = buf.roughness[hit]
    print(f"{len(cos_v)} pixels; quadrature specular mean {quad.mean():.5f}")
    for model in SPECULAR_MODELS:
        sg = np.array(shade_sg(light, p, normal, view, level, specular_model=model).specular).T
        err = np.abs(sg - quad).mean(-1)
        print(f"{model}: mean |sg - quadrature| {err.mean():.5f}, sum sg / quadrature {sg.sum() / quad.sum():.3f}")
        for name, x, edges in (("n.v", cos_v, (0.0, 0.2, 0.4, 0.7, 1.01)), ("roughness", rough, (0.0, 0.3, 0.5, 0.7, 1.01))):
            for lo, hi in zip(edges[:-1], edges[1:]):
                sel = (x >= lo) & (x < hi)
                if sel.any():
                    print(f"   {name} [{lo:g}, {hi:g}): {sel.mean():.2f} of the pixels, mean |sg - quadrature| "
                          f"{err[sel].mean():.5f}, sum sg / quadrature {sg[sel].sum() / max(quad[sel].sum(), 1e-12):.3f}")


if __name__ == "__main__":
    main()
