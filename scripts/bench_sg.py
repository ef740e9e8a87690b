"""Fit spherical Gaussians to the environment maps in ../shared/data/envmaps and compare
with the fits PhySG and InvRender ship with them.

    python scripts/bench_sg.py [--envmaps ../shared/data/envmaps] [--iters 1500] [--out runs/bench-sg]

For each map: our fit with the same number of lobes as the reference, its wall time, and
both fits' errors on the full-resolution map (solid-angle weighted relative L2 of radiance,
RMS error of log(1e-3 + radiance), energy ratio). Writes ``OUT/results.json`` and, per map,
``OUT/NAME-ours.exr`` / ``NAME-reference.exr`` (the lobes as equirect maps) and a PNG strip
(map, ours, reference; tone-mapped).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import invrender  # noqa: F401
from invrender.data.image_io import linear_to_srgb, read_exr, write_exr, write_png
from invrender.light.sg import SGFitConfig, envmap_fit_error, envmap_to_lobes, load_reference_fit, lobes_to_envmap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envmaps", type=Path, default=Path(__file__).parents[1] / "../shared/data/envmaps")
    ap.add_argument("--iters", type=int, default=1500)
    ap.add_argument("--height", type=int, default=SGFitConfig.height, help="fitting resolution (rows)")
    ap.add_argument("--out", type=Path, default=Path("runs/bench-sg"))
    args = ap.parse_args()
    if not args.envmaps.is_dir():
        raise SystemExit(f"{args.envmaps}: no such directory (pass --envmaps)")
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for ref_path in sorted(args.envmaps.glob("*_sg*.npy")):
        name = ref_path.name.split("_sg")[0]
        env = read_exr(args.envmaps / f"{name}.exr")[..., :3]
        ref = load_reference_fit(ref_path)
        t0 = time.perf_counter()
        ours, _ = envmap_to_lobes(env, SGFitConfig(lobes=ref.count, iters=args.iters, height=args.height))
        dt = time.perf_counter() - t0
        row = {"map": name, "lobes": ref.count, "size": list(env.shape[:2]), "fit_s": round(dt, 1),
               "ours": envmap_fit_error(ours, env), "reference": envmap_fit_error(ref, env)}
        results.append(row)
        h, w = env.shape[:2]
        a, b = lobes_to_envmap(ours, h, w), lobes_to_envmap(ref, h, w)
        write_exr(args.out / f"{name}-ours.exr", a)
        write_exr(args.out / f"{name}-reference.exr", b)
        tm = lambda x: linear_to_srgb(x / (1.0 + x))  # noqa: E731  (Reinhard, for looking only)
        write_png(args.out / f"{name}.png", encoded=np.concatenate([tm(env), tm(a), tm(b)], 0))
        print(f"{name}: K={ref.count} fit {dt:.1f} s | ours rel_l2 {row['ours']['rel_l2']:.3f} "
              f"log_rmse {row['ours']['log_rmse']:.3f} energy {row['ours']['energy_ratio']:.3f} | "
              f"reference rel_l2 {row['reference']['rel_l2']:.3f} log_rmse {row['reference']['log_rmse']:.3f} "
              f"energy {row['reference']['energy_ratio']:.3f}")
    (args.out / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
