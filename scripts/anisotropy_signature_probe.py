"""Does the anisotropy signature separate anisotropic captures from the fit's own error?

Renders RUN's buffers once against the first CAPTURE (every capture must share its
cameras), then for each capture prints the `anisotropy` signature's partial correlation per
principal axis (``Anisotropy.signature``: the residual against the change an anisotropic
lobe makes, controlling for the model's radiance and specular part) and two variants:

- ``+rough``: also controlling for the change an isotropic roughness x0.8 and x1.25 makes
  (the fit's highlight-width error; quadrature without shadows);
- ``top20``: only the 20 % of pixels where the anisotropic change is largest.

    python scripts/anisotropy_signature_probe.py RUN CAPTURE [CAPTURE ...]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.appearance.brdf import BRDFParams
from invrender.data import load_dataset
from invrender.diagnose.buffers import load_fitted_run, render_buffers, with_photos
from invrender.diagnose.core import make_context
from invrender.diagnose.effects import corr
from invrender.diagnose.effects.base import _interior
from invrender.diagnose.where import luminance
from invrender.render.anisotropic import specular_quadrature
from invrender.nn import array3f
from invrender.variant import jit

ROUGHNESS_SCALES = (0.8, 1.25)


def roughness_changes(fitted, buf) -> list[np.ndarray]:
    """``[V, H, W, 3]`` per scale: the specular lobe with the roughness scaled, less the fitted one."""
    ns = jit()
    light, level = fitted.phys.light.light(), fitted.phys.svbrdf.cfg.specular
    hit = np.nonzero(buf.hit)
    normal, view, base = array3f(buf.normal[hit].T), array3f(-buf.view_dir[hit].T), array3f(buf.albedo[hit].T)
    rough, metal = buf.roughness[hit].astype(np.float32), ns.Float(buf.metallic[hit].astype(np.float32))
    iso, _ = specular_quadrature(light, BRDFParams(base, ns.Float(rough), metal), normal, view, [], 0.0, level)
    out = []
    for s in ROUGHNESS_SCALES:
        lobe, _ = specular_quadrature(light, BRDFParams(base, ns.Float(np.clip(rough * s, 0.0, 1.0)), metal),
                                      normal, view, [], 0.0, level)
        change = np.zeros(buf.radiance.shape, np.float32)
        change[hit] = lobe - iso
        out.append(change)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("captures", nargs="+")
    args = ap.parse_args()
    fitted = load_fitted_run(args.run, args.captures[0])
    buf = render_buffers(fitted, quiet=True)
    n_axes = len(buf.anisotropic_change)
    # the roughness changes ride along as extra "axes", so the footprint filter treats them alike
    buf = dataclasses.replace(buf, anisotropic_change=np.stack([*buf.anisotropic_change, *roughness_changes(fitted, buf)]))
    for capture in args.captures:
        ctx = make_context(with_photos(buf, load_dataset(capture)))
        m = ctx.split.train_mask() & _interior(ctx)
        res = luminance(ctx.residual)[m]
        changes = [luminance(ctx.cov * c)[m] for c in ctx.buf.anisotropic_change]
        base = [np.ones(len(res)), luminance(ctx.obj)[m], luminance(ctx.cov * ctx.buf.specular)[m]]
        top = np.max(np.abs(np.stack(changes[:n_axes])), 0)
        top = top >= np.quantile(top, 0.8)

        def partial(controls, sel):
            c = np.stack([x[sel] for x in controls], -1)

            def beyond(y):
                return y - c @ np.linalg.lstsq(c, y, rcond=None)[0]

            r = beyond(res[sel])
            return [round(corr(r, beyond(changes[i][sel])), 4) for i in range(n_axes)]

        every = np.ones(len(res), bool)
        print(f"{capture}: signature {partial(base, every)}  +rough {partial(base + changes[n_axes:], every)}  "
              f"top20 {partial(base, top)}", flush=True)


if __name__ == "__main__":
    main()
