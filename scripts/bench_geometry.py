#!/usr/bin/env python3
"""Geometry benchmark: fit the default scene with each SDF encoding and report speed and quality.

    python scripts/bench_geometry.py --out runs/bench [--encodings hashgrid,frequency]
        [--iters 2500,60] [--warm] [--dataset DIR] [--json runs/bench/bench.json]

The dataset defaults to the default scene (scenes/knot.toml: 32 views at 128x128, every 8th
view held out = 4), rendered first if missing. For each encoding it measures, in a fresh
process per fit (so "cold" includes JIT compilation with an empty kernel cache):

* wall time of the fit with an empty Dr.Jit kernel cache (cold) and, with ``--warm``, again
  with the cache filled by the first run, and the first step's time in both (= compile cost);
* peak resident memory;
* rays per second: primal (trace + shade a full 128x128 view, no gradients; median of 6 warm
  calls, timed to the end of the kernels with ``dr.sync_thread``) and training
  (rays of a step / step time, with gradients, backward and Adam);
* Chamfer-L1 (bounding-radius units and scene units), normal error and held-out PSNR/SSIM
  from ``invrender eval`` (4 rays per pixel, 64 on silhouette pixels; PSNR also without
  the silhouette refinement).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time, dataclasses
t0 = time.perf_counter()
import invrender
from invrender.presets import preset
from invrender.optim.trainer import fit
from invrender.optim.evaluate import evaluate, load_run
args = json.loads(sys.argv[1])
cfg = preset(args["preset"])
cfg.fit = dataclasses.replace(cfg.fit, iters=args["iters"], preview_every=0, checkpoint_every=10**9)
m = fit(args["dataset"], args["out"], cfg, quiet=True)
fit_wall = time.perf_counter() - t0
r0 = evaluate(args["out"], args["dataset"], spp=4, edge_spp=0)
r = evaluate(args["out"], args["dataset"], spp=4)  # + 64 rays on silhouette pixels (the default)
# primal speed: trace + shade one full held-out view, twice (the second is warm)
import numpy as np, drjit as dr
from invrender import load_dataset
from invrender.camera.pinhole import CameraRig
from invrender.geometry.trace import sphere_trace
vs = load_dataset(args["dataset"])
_, model = load_run(args["out"], vs)
model.rig = CameraRig(vs.K[[0]], vs.c2w[[0]])
h, w = vs.resolution
times, trace_times = [], []
ns = invrender.variant.jit()
pix = np.arange(h * w)
for _ in range(7):
    t = time.perf_counter(); model.render_view(0, h, w, chunk=h * w); times.append(time.perf_counter() - t)
    o, d = model.rig.rays(dr.zeros(ns.UInt32, h * w), ns.Float((pix % w).astype(np.float32)), ns.Float((pix // w).astype(np.float32)))
    dr.eval(o, d); dr.sync_thread()
    # Dr.Jit launches kernels asynchronously: wait for them, or the clock stops early
    t = time.perf_counter(); tr = sphere_trace(model.sdf, o, d, cfg.trace); dr.eval(tr.t, tr.hit, tr.x); dr.sync_thread()
    trace_times.append(time.perf_counter() - t)
trace_times = sorted(trace_times[1:])  # the first call compiles
hist = m["history"]
steady = [b["elapsed_s"] - a["elapsed_s"] for a, b in zip(hist, hist[1:])]
steps_per_log = cfg.fit.log_every
step_s = (sorted(steady)[len(steady) // 2] / steps_per_log) if steady else float("nan")
out = {
    "fit_wall_s": fit_wall, "fit_seconds": m["fit_seconds"], "first_step_s": m["first_step_seconds"],
    "median_step_s": step_s, "train_rays_per_s": cfg.fit.batch_rays / step_s if steady else None,
    "primal_render_rays_per_s": h * w / sorted(times[1:])[len(times[1:]) // 2],
    "trace_rays_per_s": h * w / trace_times[len(trace_times) // 2], "trace_rays_per_s_best": h * w / trace_times[0],
    "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    **{k: r.get(k) for k in ["chamfer_l1_radius", "chamfer_l1_world", "normal_error_deg", "psnr", "psnr_masked", "ssim", "mask_iou"]},
    "psnr_no_edge_spp": r0.get("psnr"), "psnr_masked_no_edge_spp": r0.get("psnr_masked"),
}
print("RESULT " + json.dumps(out))
"""


def run_child(args: dict, cache_dir: str) -> dict:
    env = dict(os.environ, DRJIT_CACHE_DIR=cache_dir)
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(args)], capture_output=True, text=True,
                          env=env, cwd=REPO)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    raise RuntimeError(f"benchmark child failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/bench")
    ap.add_argument("--dataset", default=None, help="capture to fit (default: render scenes/knot.toml)")
    ap.add_argument("--encodings", default="hashgrid,frequency")
    ap.add_argument("--iters", default="2500,60", help="iterations per encoding, same order")
    ap.add_argument("--warm", action="store_true", help="also rerun each fit with the kernel cache filled")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    dataset = Path(a.dataset) if a.dataset else out / "knot"
    if not (dataset / "cameras.npz").exists():
        from invrender import synth

        synth(REPO / "scenes" / "knot.toml", dataset, overwrite=True)
    presets = {"hashgrid": "fast", "frequency": "idr"}
    results = {}
    for enc, iters in zip(a.encodings.split(","), [int(x) for x in a.iters.split(",")]):
        cache = tempfile.mkdtemp(prefix="drjit-cache-")
        cold = run_child({"preset": presets[enc], "iters": iters, "dataset": str(dataset),
                          "out": str(out / f"{enc}-cold-{int(time.time())}")}, cache)
        entry = {"iters": iters, "cold": cold}
        if a.warm:
            entry["warm"] = run_child({"preset": presets[enc], "iters": iters, "dataset": str(dataset),
                                       "out": str(out / f"{enc}-warm-{int(time.time())}")}, cache)
        results[enc] = entry
        print(enc, json.dumps(entry, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
