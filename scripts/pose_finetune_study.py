"""Does a fine-tune of the geometry with camera refinement close more of a pose error's
held-out gap than the camera refinement on the frozen model?

In ``--mode full`` of the validation the pose-error capture is fitted with the default fit,
which refines no camera: its geometry is a compromise between views that disagree by about
2.4 px, and the diagnosis's `pose_error` extension (each view's camera refined against the
frozen model) closes 0.12 of the held-out gap on the `knot` 1x (docs/benchmarks.md). This
study resumes the run's geometry stage for STEPS more steps with ``train_cameras`` on, as the
diagnosis's fine-tune of a `pose_error` verdict did in the thirty-third session
(``optim.trainer.finetune_poses``; the corrections start at zero, or at the diagnosis's
frozen-model refinement with ``--init-from``), fits the material and light again from
scratch (``--material-iters``), and scores the `pose_error` extension on the fine-tuned
run's held-out views, whose cameras it refines on the frozen fine-tuned model. With
``--refit`` the captures are fitted again from scratch instead, STEPS geometry steps with
the training poses refined from the written ones and then ``--material-iters`` material
steps, as the diagnosis does now (``optim.trainer.refit_with_cameras``).

    python scripts/pose_finetune_study.py RUN CAPTURE OUT --report DIAG [--steps 1000] [--refit]
        [--camera-lr 3e-3] [--init-from] [--material-iters 500] [--truth CAPTURE_WITH_TRUE_CAMERAS]

``--report`` is the run's diagnosis (its ``report.json`` gives the held-out base and the
floor). ``--truth``: a capture of the same camera layout with the true cameras (the
validation's clean capture of the scene); the study then reports the training cameras'
reprojection error against them (median px over points of the bounding sphere at half its
radius, after the similarity that best maps the rig onto the true one), before and after.
Writes ``OUT/study.json``; the fine-tuned run is ``OUT/run``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.camera.pinhole import apply_pose_corrections, rig_reprojection_px
from invrender.data import load_dataset
from invrender.diagnose import LIBRARY, DiagnoseConfig, prepare
from invrender.diagnose.core import score
from invrender.optim.material import MaterialFitConfig, fit_material
from invrender.optim.trainer import finetune_poses, refit_with_cameras

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("run", type=Path)
ap.add_argument("capture")
ap.add_argument("out", type=Path)
ap.add_argument("--report", type=Path, required=True, help="the run's diagnosis directory")
ap.add_argument("--steps", type=int, default=1000)
ap.add_argument("--camera-lr", type=float, default=3e-3, help="fit.camera_lr of the fine-tune (the schedule scales it)")
ap.add_argument("--init-from", action="store_true", help="start from the report's frozen-model camera refinement")
ap.add_argument("--refit", action="store_true", help="fit the captures again from scratch (STEPS geometry steps, "
                "--material-iters material steps) instead of going on from the run")
ap.add_argument("--material-iters", type=int, default=500, help="0: geometry and cameras only, no scoring")
ap.add_argument("--truth", default=None, help="a capture with the true cameras of the same layout")
args = ap.parse_args()

report = json.loads((args.report / "report.json").read_text())
base = {"l1": report["gap"]["heldout_l1"], "floor_l1": report["gap"]["floor_l1"]}
meta = json.loads((args.run / "meta.json").read_text())
train_ids = meta["train_views"]
run = args.out / "run"
start = (np.zeros((len(train_ids), 3)), np.zeros((len(train_ids), 3)))  # (omega, tau) per training view
if args.init_from:
    cams = next(e for e in report["effects"] if e["name"] == "pose_error")["params"]["cameras"]
    ids = report["gap"]["view_ids"]
    start = (np.array([cams[ids.index(v)]["omega"] for v in train_ids]),
             np.array([cams[ids.index(v)]["tau_world"] for v in train_ids]))

if args.refit and (args.init_from or args.material_iters < 1):
    raise SystemExit("--refit starts from the written cameras and needs --material-iters >= 1")
res = {"run": str(args.run), "capture": args.capture, "steps": args.steps, "camera_lr": args.camera_lr,
       "init_from_report": args.init_from, "refit": args.refit, "base": base}
t = time.perf_counter()
if args.refit:
    m = refit_with_cameras(args.run, run, args.steps, args.camera_lr, args.material_iters, dataset=args.capture,
                           quiet=True)
    res["geometry_seconds"] = round(m["geometry"]["fit_seconds"], 1)
    res["material_seconds"] = round(time.perf_counter() - t - m["geometry"]["fit_seconds"], 1)
else:
    finetune_poses(args.run, run, args.steps, args.camera_lr, corrections=start)
    res["geometry_seconds"] = round(time.perf_counter() - t, 1)

if args.truth:
    written, truth = load_dataset(args.capture), load_dataset(args.truth)
    pos = [written.view_ids.index(v) for v in train_ids]
    fitted = dict(np.load(sorted(run.glob("checkpoints/ckpt-*.npz"))[-1]))
    refined = apply_pose_corrections(written.c2w[pos], fitted["param/cam/camera.omega"].reshape(-1, 3),
                                     fitted["param/cam/camera.tau"].reshape(-1, 3))
    initial = apply_pose_corrections(written.c2w[pos], *start)

    def reprojection_px(c2w: np.ndarray) -> float:
        """Median over the training views of the px between the points imaged by *c2w* [n, 4,
        4], aligned to the true rig, and by the true cameras (:func:`rig_reprojection_px`)."""
        return round(float(np.median(rig_reprojection_px(c2w, truth.c2w[pos], written.K[pos]))), 3)

    res["train_reprojection_px"] = {"written": reprojection_px(written.c2w[pos]), "start": reprojection_px(initial),
                                    "fine_tuned": reprojection_px(refined)}
    print("training cameras' reprojection error (px):", res["train_reprojection_px"], flush=True)

if args.material_iters > 0:
    if not args.refit:
        t = time.perf_counter()
        fit_material(run, mc=MaterialFitConfig(iters=args.material_iters), quiet=True)
        res["material_seconds"] = round(time.perf_counter() - t, 1)
    cfg = DiagnoseConfig(effects=("pose_error",), model_limits=False)
    t = time.perf_counter()
    ctx = prepare(run, args.capture, cfg).context(cfg)
    ext = LIBRARY["pose_error"].extend(ctx)
    s = score(ctx, ext.prediction, ext.noise)
    res["diagnosis_seconds"] = round(time.perf_counter() - t, 1)
    span = base["l1"] - base["floor_l1"]
    res["fine_tuned"] = {"heldout_l1": s["l1_before"], "with_pose_extension": s["l1_after"],
                         "gap_closed_alone": (base["l1"] - s["l1_before"]) / span,
                         "gap_closed_with_extension": (base["l1"] - s["l1_after"]) / span}
    frozen = next(e for e in report["effects"] if e["name"] == "pose_error")
    res["frozen_extension_gap_closed"] = frozen["gap_closed"]
    print(json.dumps(res["fine_tuned"], indent=1), flush=True)
(args.out / "study.json").write_text(json.dumps(res, indent=1))
