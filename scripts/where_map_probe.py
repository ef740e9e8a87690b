"""Localisation IoU (validate_diagnosis.top_iou, held-out views) of the raw residual and of its
local mean (invrender.diagnose.where.local_mean) at a few widths, against |gt/effect|, from
stored diagnoses (their residual/ maps).

    python scripts/where_map_probe.py DIAG_DIR...   (DIAG_DIR = OUT/diagnoses/CASE of validate_diagnosis)"""
import json
import sys
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (before drjit)
from invrender.data.image_io import read_exr, read_exr_channels
from invrender.diagnose.where import local_mean

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validate_diagnosis import top_iou  # noqa: E402

for d in map(Path, sys.argv[1:]):
    case = d.parent.parent / "cases" / d.name
    rep = json.loads((d / "report.json").read_text())
    rows: dict[str, list] = {}
    for vid in rep["gap"]["heldout_views"]:
        g = np.abs(read_exr(case / "gt" / "effect" / f"{vid:04d}.exr")).mean(-1) if (case / "gt" / "effect").is_dir() else None
        if g is None or g.max() <= 0:
            continue
        ch = read_exr_channels(d / "residual" / f"{vid:04d}.exr")
        dom = ch["domain"][None] > 0.5
        err = np.abs(np.stack([ch["R"], ch["G"], ch["B"]], -1)).mean(-1)[None]
        cand = {"where/": read_exr(d / "where" / f"{vid:04d}.exr", names=("Y",))[..., 0],
                "raw": np.where(dom[0], err[0], 0)}
        for s in (1.0, 1.5, 2.0):
            cand[f"local {s:g}"] = local_mean(err, dom, s)[0]
        for k, m in cand.items():
            rows.setdefault(k, []).append(top_iou(m, g))
    print(f"{d.name:30s} verdict {rep['verdict']['effect']:16s}",
          "  ".join(f"{k} {np.mean(v):.3f}" for k, v in rows.items()))
