"""Time `invrender.render.anisotropic.specular_quadrature` on 5000 random points, 3 tangent
fields, 128 SG lobes with per-lobe visibility (docs/benchmarks.md, "Speed"): the first call
includes compiling its kernels, the later ones reuse them.

    python scripts/bench_anisotropic_quadrature.py [--points 5000] [--samples 256]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.appearance.brdf import BRDFParams
from invrender.light.sg import SGLight, initial_lobes
from invrender.render.anisotropic import azimuthal_tangent, specular_quadrature
from invrender.variant import jit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--samples", type=int, default=256)
    args = ap.parse_args()
    ns = jit()
    rng = np.random.default_rng(0)
    n = args.points
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    view = normal + 0.3 * rng.normal(size=(n, 3))
    view /= np.linalg.norm(view, axis=1, keepdims=True)

    def a3(a):
        return ns.Array3f(np.ascontiguousarray(a.T, np.float32))

    p = BRDFParams(a3(rng.uniform(0, 1, (n, 3))), ns.Float(rng.uniform(0.2, 0.6, n).astype(np.float32)),
                   ns.Float(np.zeros(n, np.float32)))
    light = SGLight.from_lobes(initial_lobes(128))
    vis = ns.Float(rng.uniform(0, 1, n * 128).astype(np.float32))
    x = a3(rng.normal(size=(n, 3)) * 0.5)
    tangents = [azimuthal_tangent(x, a3(normal), axis, np.zeros(3)) for axis in np.eye(3)]
    for run in range(3):
        t0 = time.perf_counter()
        specular_quadrature(light, p, a3(normal), a3(view), tangents, 0.8, 0.5, visibility=vis, n_samples=args.samples)
        print(f"call {run + 1}: {time.perf_counter() - t0:.2f} s ({n} points, 3 axes, {args.samples} directions)")


if __name__ == "__main__":
    main()
