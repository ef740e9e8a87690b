"""The vignetting signature of every stored case of a shared validation round, recomputed with
this tree's code beside the stored report's: which cases' support the gate changes.

    python scripts/vignetting_gate_probe.py RUN VALDIR [VALDIR ...]

RUN: the shared fit the round diagnosed against; VALDIR: a `validate_diagnosis.py --mode shared
--out` directory (its `cases/` and `diagnoses/`). Prints one JSON line per case: the stored
verdict, the vignetting row's support as stored and now, the slope against the model (`t`),
and against the run's own photos (`paired_t`, the within-point slope `within`, the slope across
the points `pooled`, the fall-off at the object's edge `paired_falloff`). Only the renders are
made (no path-traced layers); pose-error captures are skipped (their cameras differ from the
run's, so no own photos pair with them, and each costs two renders)."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import invrender  # noqa: F401  (before drjit)
from invrender.diagnose import DiagnoseConfig
from invrender.diagnose.core import SharedRenders, prepare
from invrender.diagnose.effects import LIBRARY


def main(run: str, rounds: list[str]) -> None:
    cfg = DiagnoseConfig(effects=("vignetting",))  # the renders only: no path-traced layers
    shared = SharedRenders(run, cfg)
    for val in rounds:
        for case in sorted((Path(val) / "cases").iterdir()):
            rep_p = Path(val) / "diagnoses" / case.name / "report.json"
            if not rep_p.exists() or "pose_error" in case.name:
                continue
            rep = json.loads(rep_p.read_text())
            row = next(r for r in rep["effects"] if r["name"] == "vignetting")
            t0 = time.perf_counter()
            prep = prepare(run, str(case), cfg, quiet=True, **shared.inputs(str(case)))
            sig = LIBRARY["vignetting"].signature(prep.context(cfg))
            st = sig.stats
            nan = float("nan")
            print(json.dumps({"case": case.name, "verdict": rep["verdict"]["effect"],
                              "stored_supported": row["supported"], "supported": bool(sig.supported),
                              "gap_closed": round(row["gap_closed"], 3),
                              "stored_t": round(row["signature_stats"]["relative_slope_t"], 2),
                              "t": round(st["relative_slope_t"], 2), "paired_t": round(st.get("paired_slope_t", nan), 2),
                              "within": round(st.get("paired_slope_r2", nan), 3),
                              "pooled": round(st.get("paired_pooled_slope_r2", nan), 3),
                              "paired_falloff": round(st.get("paired_falloff_at_object_edge", nan), 4),
                              "falloff": round(st["falloff_at_object_edge"], 4),
                              "seconds": round(time.perf_counter() - t0, 1)}), flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2:])
