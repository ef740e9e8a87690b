"""Would a sharper, metallic BRDF explain a fit's highlight gap, given a light refitted for
it? For a fitted run and its own capture: the whole light refitted from scratch on the
light probe's basis (:func:`invrender.diagnose.buffers.probe_basis`, 1024 lobes) by the
light-resolution limit's fit (least absolute deviations, cross-validated ridge) on the
training views' sampled pixels, scored on the held-out views, first with the fitted BRDF
(which should reproduce the base model) and then with the BRDF replaced by a uniform metal
(metallic 1, the fitted base colour as its reflectance) at each given roughness.

    python scripts/sharper_material_probe.py RUN CAPTURE [--roughness 0.15 0.3 0.5]

Geometry and visibility stay the fitted ones. Prints the held-out and training L1 per
material. Renders the model's buffers once (1.5-5 min) and one probe per roughness, each
with its fit 30-75 s (63-71 s for the 66-view real head).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.appearance.brdf import BRDFParams
from invrender.diagnose.buffers import load_fitted_run, render_light_probe
from invrender.diagnose.core import DiagnoseConfig, prepare
from invrender.diagnose.limits import fit_finer_light, predict_light_change, probe_samples
from invrender.variant import jit


class UniformMetal:
    """The fitted SVBRDF's base colour with metallic 1 and one roughness everywhere."""

    def __init__(self, fitted_svbrdf, roughness: float):
        self.inner, self.roughness, self.cfg = fitted_svbrdf, roughness, fitted_svbrdf.cfg

    def __call__(self, x, feature):
        import drjit as dr

        ns = jit()
        p = self.inner(x, feature)
        n = dr.width(p.roughness)
        return BRDFParams(p.base_color, dr.full(ns.Float, self.roughness, n), dr.full(ns.Float, 1.0, n))


def whole_light_refit(ctx, probe) -> dict:
    split = ctx.split
    v, y, x, R, photo, base = probe_samples(ctx, probe)
    train = np.isin(v, split.train)
    held = np.isin(v, split.held) & ~split.fit_block[y, x]
    a, mu = fit_finer_light(R[train], photo[train], v[train])
    return {"heldout_l1_base": float(np.abs(photo[held] - base[held]).mean()),
            "heldout_l1_refit": float(np.abs(photo[held] - predict_light_change(R[held], a)).mean()),
            "train_l1_base": float(np.abs(photo[train] - base[train]).mean()),
            "train_l1_refit": float(np.abs(photo[train] - predict_light_change(R[train], a)).mean()), "ridge": mu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("capture")
    ap.add_argument("--roughness", type=float, nargs="+", default=[0.15, 0.3, 0.5])
    args = ap.parse_args()
    cfg = DiagnoseConfig(effects=())
    prep = prepare(args.run, args.capture, cfg)
    if prep.buffers.independent:
        raise SystemExit(f"{args.capture} is not the run's own capture: this probe scores on the run's held-out views")
    ctx = prep.context(cfg)
    print("fitted BRDF:", whole_light_refit(ctx, prep.buffers.light_probe), flush=True)
    fitted = load_fitted_run(args.run, args.capture)
    interior = prep.buffers.hit & (prep.buffers.coverage >= 1.0)
    original = fitted.phys.svbrdf
    for r in args.roughness:
        t0 = time.perf_counter()
        fitted.phys.svbrdf = UniformMetal(original, r)
        try:
            probe = render_light_probe(fitted, interior)
        finally:
            fitted.phys.svbrdf = original
        print(f"metal, roughness {r}:", whole_light_refit(ctx, probe), f"({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
