"""Tried and not kept (docs/benchmarks.md, "Validation on withheld effects"): analyse a fitted
run's photos twice, against the model and against the model with its albedo flattened to
the median of each material cluster, to show effects that a fit baked into its albedo.

    python scripts/try_flattened_albedo.py RUN CASE [--k 3]

Prints the verdict, the scale refit and each effect's (gap closed, beyond the scale,
supported) for both. The near light is fitted without shadow rays here (no SDF tracing).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.diagnose.buffers import load_fitted_run, render_buffers
from invrender.diagnose.core import DiagnoseConfig, analyse
from invrender.diagnose.effects import diffuse_shading
from invrender.diagnose.pathtraced import render_layers
from invrender.diagnose.where import material_clusters

EFFECTS = ("exposure", "white_balance", "tone_curve", "vignetting", "noise", "defocus", "subsurface",
           "interreflection", "near_light")


def flatten(buf, k: int):
    """*buf* with its albedo replaced by the median albedo of its material cluster (k-means
    of albedo and roughness) and its diffuse part rescaled to match."""
    cl = material_clusters(buf, k=k)
    hit = cl >= 0
    flat = buf.albedo.copy()
    for c in range(int(cl.max()) + 1):
        m = cl == c
        if m.any():
            flat[m] = np.exp(np.median(np.log(np.maximum(buf.albedo[m], 1e-3)), 0))
    diffuse = np.where(hit[..., None], diffuse_shading(buf) * flat * (1 - buf.metallic[..., None]), buf.diffuse)
    delta = diffuse - buf.diffuse
    return dataclasses.replace(buf, albedo=np.where(hit[..., None], flat, buf.albedo), diffuse=diffuse,
                               radiance=buf.radiance + delta, radiance_unshadowed=buf.radiance_unshadowed + delta)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("case")
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--out", default="runs/try-flattened")
    args = ap.parse_args()
    fitted = load_fitted_run(args.run, args.case)
    buf = render_buffers(fitted, quiet=True)
    layers = render_layers(fitted, list(range(buf.n_views)), DiagnoseConfig.pathtrace_spp, DiagnoseConfig.bounces)
    for label, b in (("model", buf), ("flattened albedo", flatten(buf, args.k))):
        rep = analyse(b, f"{args.out}/{label.replace(' ', '-')}", DiagnoseConfig(effects=EFFECTS), layers=layers, quiet=True)
        print(f"{label}: verdict {rep['verdict']['effect']}, held-out L1 {rep['gap']['heldout_l1']:.4f}, "
              f"scale refit {rep['scale_refit']['gap_closed']:.3f}")
        for r in rep["effects"]:
            beyond = r.get("beyond_scale_gap_closed")
            print(f"  {r['name']:16s} {r['gap_closed']:+.3f}  beyond scale {beyond if beyond is None else round(beyond, 3)}"
                  f"  supported {r['supported']}")


if __name__ == "__main__":
    main()
