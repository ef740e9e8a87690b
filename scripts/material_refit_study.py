"""Fit a run's material stage again and diagnose captures against it (shared mode).

    python scripts/material_refit_study.py RUN ITERS OUT [CAPTURE ...]

RUN is a copy of a fitted run (its geometry is kept): without ``material_config.json`` its
material-and-light stage is fitted again with ``MaterialFitConfig(iters=ITERS)`` (the other
settings at their defaults) and evaluated (``evaluate_material``). Each CAPTURE (same
cameras as the run's) is then diagnosed against it as ``scripts/validate_diagnosis.py
--mode shared`` does (the model and the path-traced layers rendered once), into
``OUT/<capture name>``, and one JSON line per capture is printed: the verdict, the held-out
and floor L1, the anisotropy signature and, for an effect capture (named
``scene-effect-strength-sSEED``), the true effect's gap closed, localisation IoU and share of
the gap.
"""

import json
import sys
import time
from pathlib import Path

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.diagnose.core import SharedRenders, diagnose
from invrender.optim.material import MaterialFitConfig, evaluate_material, fit_material, material_stage_complete

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validate_diagnosis import localisation, true_effect_share  # noqa: E402

if len(sys.argv) < 4:
    sys.exit(__doc__)
run, iters, out = Path(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
cases = [Path(c) for c in sys.argv[4:]]
if not material_stage_complete(run):
    t = time.time()
    fit_material(run, mc=MaterialFitConfig(iters=iters), quiet=True)
    print("material fit", round(time.time() - t), "s", flush=True)
    ev = evaluate_material(run)
    print("eval", json.dumps({k: v for k, v in ev.items() if k != "per_view"}), flush=True)
if not cases:
    sys.exit(0)
shared = SharedRenders(run)
t = time.time()
shared.inputs(str(cases[0]))
print("buffers and layers", round(time.time() - t), "s", flush=True)
for c in cases:
    t = time.time()
    rep = diagnose(run, str(c), out / c.name, quiet=True, **shared.inputs(str(c)))
    eff = {e["name"]: e for e in rep["effects"]}
    true = c.name.split("-")[1]
    row = {"case": c.name, "verdict": rep["verdict"]["effect"], "heldout_l1": round(rep["gap"]["heldout_l1"], 5),
           "floor": round(rep["gap"]["floor_l1"], 5), "anisotropy_signature": eff["anisotropy"]["signature"]}
    if true != "clean":
        row.update(gap_closed=round(eff[true]["gap_closed"], 3),
                   iou=localisation(out / c.name, c, rep["gap"]["heldout_views"]),
                   true_share=true_effect_share(out / c.name, c, rep))
    row["seconds"] = round(time.time() - t)
    print(json.dumps(row), flush=True)
