"""Would a sharper, metallic BRDF, or a near-field light, explain a fit's highlight gap,
given a light refitted for it? For a fitted run and its own capture: the whole light
refitted from scratch on the light probe's basis (:func:`invrender.diagnose.buffers.probe_basis`,
1024 lobes) by :func:`invrender.diagnose.limits.refit_whole_light` (least absolute
deviations, cross-validated ridge) on the training views' sampled pixels, scored on the
held-out views, first with the fitted BRDF (which should reproduce the base model) and then
with the BRDF replaced by a uniform metal (metallic 1, the fitted base colour as its
reflectance) at each given roughness.

    python scripts/sharper_material_probe.py RUN CAPTURE [--roughness 0.15 0.3 0.5]
        [--radius inf 3 2] [--buffers PKL] [--json OUT]

``--radius``: the basis at infinity (``inf``, a distant light, as the model has) or on a
sphere of that radius about the object (normalised frame: the object's bounding sphere has
radius 1), a near-field room seen with parallax (:func:`invrender.light.sg.proxy_sphere_lobes`).
For each finite radius the fitted BRDF's row also gives the light-resolution limit with that
basis (``limits.light_resolution``: the near-field lobes *added* to the fitted light).
``--buffers``: the model's buffers pickled by ``scripts/light_resolution_probe.py --keep``
instead of rendering them again.

Geometry and visibility stay the fitted ones. Prints the held-out and training L1 per
material and radius. Renders the model's buffers once (1.5-5 min) and one probe per
material and radius, each with its fit 30-75 s (63-71 s for the 66-view real head).
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import time

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.appearance.brdf import BRDFParams
from invrender.diagnose.buffers import load_fitted_run, render_light_probe
from invrender.diagnose.core import DiagnoseConfig, gap_region_of, prepare
from invrender.diagnose.limits import light_resolution, refit_whole_light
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("capture")
    ap.add_argument("--roughness", type=float, nargs="*", default=[0.15, 0.3, 0.5])
    ap.add_argument("--radius", type=float, nargs="+", default=[math.inf])
    ap.add_argument("--buffers", default=None, help="pickled ModelBuffers of RUN against CAPTURE")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    args = ap.parse_args()
    cfg = DiagnoseConfig(effects=(), parallax_radii=())  # the radii are --radius here
    buffers = None
    if args.buffers:
        with open(args.buffers, "rb") as f:
            buffers = pickle.load(f)
    prep = prepare(args.run, args.capture, cfg, buffers=buffers)
    if prep.buffers.independent:
        raise SystemExit(f"{args.capture} is not the run's own capture: this probe scores on the run's held-out views")
    ctx = prep.context(cfg)
    region = gap_region_of(ctx, cfg.top_fraction)
    fitted = load_fitted_run(args.run, args.capture)
    interior = prep.buffers.hit & (prep.buffers.coverage >= 1.0)
    original = fitted.phys.svbrdf
    rows = []
    for radius in args.radius:
        near = None if math.isinf(radius) else radius
        for rough in [None, *args.roughness]:
            t0 = time.perf_counter()
            if rough is None and near is None and prep.buffers.light_probe is not None:
                probe = prep.buffers.light_probe
            else:
                fitted.phys.svbrdf = original if rough is None else UniformMetal(original, rough)
                try:
                    probe = render_light_probe(fitted, interior, radius=near)
                finally:
                    fitted.phys.svbrdf = original
            row = {"material": "fitted" if rough is None else f"metal, roughness {rough}", "radius": radius,
                   **refit_whole_light(ctx, probe)}
            if rough is None:
                lim = light_resolution(ctx, region, probe=probe)
                row["added_light"] = None if lim is None else {
                    k: lim[k] for k in ("gap_closed", "gain_gap_closed", "beyond_gain_gap_closed", "beyond_gain_se",
                                        "region_gap_closed")}
            row["seconds"] = time.perf_counter() - t0
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    best = min(rows, key=lambda r: r["heldout_l1_refit"])
    print(f"best held-out L1 {best['heldout_l1_refit']:.5f} ({best['material']}, radius {best['radius']}), "
          f"base {best['heldout_l1_base']:.5f}")


if __name__ == "__main__":
    main()
