"""How much of a near light an own fit leaves: the `near_light` extension's light, and the
capture's true light (`gt/scene.json`), each fitted to a run's training pixels as gain +
diffuse + specular parts (the extension's least-absolute-deviations fit, no shadow rays),
with the held-out L1 before and after (docs/benchmarks.md, round of 2026-12-17).

    python scripts/probe_near_light.py RUN CASE

CASE is a synthetic capture with the `near_light` effect (its true position is read from
`gt/scene.json` and taken into the run's normalised coordinates).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.diagnose.core import DiagnoseConfig, prepare
from invrender.diagnose.effects import NearLight, l1_lstsq


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("case")
    args = ap.parse_args()
    meta = json.loads((Path(args.case) / "gt" / "scene.json").read_text())
    if "near_light" not in meta["effect_params"]:
        raise SystemExit(f"{args.case}: no near_light in gt/scene.json effect_params")
    prep = prepare(args.run, args.case, DiagnoseConfig(effects=("near_light",)), quiet=False)
    fitted, ctx = prep.fitted, prep.context()
    buf, split = ctx.buf, ctx.split
    light = NearLight()
    found, _, explained = light._fit(ctx)
    # world -> normalised: to_world is a scale and a shift
    origin = fitted.vs.to_world(np.zeros((1, 3)))[0]
    scale = fitted.vs.to_world(np.eye(3)[:1])[0, 0] - origin[0]
    true_pos = (np.array(meta["effect_params"]["near_light"]["position"]) - origin) / scale
    true_intensity = np.array(meta["effect_params"]["near_light"]["intensity"]) / scale**2
    print(f"found {found.round(3)} (explained beyond a gain {explained:.4f}); "
          f"true {true_pos.round(3)}, intensity {true_intensity.round(3)} (normalised)")
    tm, em = split.train_mask() & buf.hit, split.eval_mask()
    photo_err = np.abs(ctx.base - buf.photo).mean(-1)
    for name, pos in (("found", found), ("true", true_pos)):
        diffuse, specular = np.zeros_like(ctx.obj), np.zeros_like(ctx.obj)
        diffuse[buf.hit], specular[buf.hit] = light._shading(ctx, pos, buf.hit)
        coef = np.zeros((3, 3))
        for c in range(3):
            A = np.stack([ctx.obj[..., c][tm], (ctx.cov[..., 0] * diffuse[..., c])[tm],
                          (ctx.cov[..., 0] * specular[..., c])[tm]], -1)
            coef[c] = l1_lstsq(A, ctx.target_obj[..., c][tm], nonneg=(1, 2))
        pred = ctx.image(ctx.obj * coef[:, 0] + ctx.cov * (diffuse * coef[:, 1] + specular * coef[:, 2]))
        err = np.abs(pred - buf.photo).mean(-1)
        print(f"{name:5s} held-out L1 {photo_err[em].mean():.5f} -> {err[em].mean():.5f}; "
              f"gain {coef[:, 0].round(3)}, diffuse {coef[:, 1].round(3)}, specular {coef[:, 2].round(3)}")


if __name__ == "__main__":
    main()
