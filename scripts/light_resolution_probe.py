"""The light's limits (``invrender.diagnose.limits.light_resolution`` and ``light_parallax``)
of fitted runs against captures, without the effects: the time of the light probes' render
and of their fits, and the figures ``report.json`` gives as ``model_limits``.

    python scripts/light_resolution_probe.py RUN CAPTURE [RUN CAPTURE ...] [--keep DIR]

RUN is a fitted run (material stage), CAPTURE the photos (the run's own, or another capture
of the object: then every view is scored by cross-fitting). ``--keep DIR``: also pickle each
pair's buffers into DIR (to study the refit without rendering again). Rendering the buffers
takes 1.5-5 min per pair on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from pathlib import Path

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.diagnose.core import DiagnoseConfig, gap_region_of, prepare
from invrender.diagnose.limits import light_parallax, light_resolution


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="RUN CAPTURE [RUN CAPTURE ...]")
    ap.add_argument("--keep", type=Path, default=None)
    args = ap.parse_args()
    if len(args.pairs) % 2:
        ap.error("give RUN CAPTURE pairs")
    cfg = DiagnoseConfig(effects=())
    for run, capture in zip(args.pairs[::2], args.pairs[1::2]):
        prep = prepare(run, capture, cfg)
        ctx = prep.context(cfg)
        region = gap_region_of(ctx, cfg.top_fraction)
        t0 = time.perf_counter()
        out = light_resolution(ctx, region)
        t1 = time.perf_counter()
        parallax = light_parallax(ctx, region)
        print(json.dumps({"run": run, "capture": capture, "probe_render_s": prep.buffers.timings.get("light_probe"),
                          "fit_s": t1 - t0, "parallax_fit_s": time.perf_counter() - t1, "light_resolution": out,
                          "light_parallax": parallax}, indent=1))
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            with open(args.keep / f"{Path(run).name}--{Path(capture).name}.pkl", "wb") as f:
                pickle.dump(prep.buffers, f)


if __name__ == "__main__":
    main()
