"""Does a brief fine-tune of the material and light through an effect's extension close more
of the held-out gap than the extension on the frozen model?

The diagnosis fits each extension on the frozen model, with only a per-channel gain of the
object for "the brief light and material refit" (docs/diagnosis.md, Limits). Where the fit
absorbed part of an effect into its albedo or light (``--mode full`` of the validation), a
real fine-tune might give some of it back to the extension. This study fits the extension
on the frozen model, takes what it adds out of the training photos (photo - (E(model) -
model), linear), fine-tunes the run's material and light on them for STEPS steps from the
fitted ones (a third of the material stage's learning rates), renders the model again, fits
the extension again and scores it on the run's held-out views. As a control, the same
fine-tune runs on the raw photos: extra steps alone also move the held-out L1.

    python scripts/extension_finetune_study.py RUN CAPTURE EFFECT STEPS OUT REPORT_DIR

REPORT_DIR is the case's diagnosis (its ``report.json`` gives the noise floor). Writes
``OUT/result.json`` (gap closed = (L_base - L) / (L_base - L_floor) of the frozen extension,
of each fine-tuned model alone and with its extension) and leaves the two fine-tuned copies
of the run in ``OUT``.
"""

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.diagnose import LIBRARY, DiagnoseConfig, prepare
from invrender.diagnose.core import score
from invrender.optim.material import finetune_material

if len(sys.argv) != 7:
    sys.exit(__doc__)
run, capture, effect, steps, out = Path(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4]), Path(sys.argv[5])
floor = json.loads((Path(sys.argv[6]) / "report.json").read_text())["gap"]["floor_l1"]
out.mkdir(parents=True, exist_ok=True)
cfg = DiagnoseConfig(effects=(effect,), model_limits=False)
eff = LIBRARY[effect]
t0 = time.time()
ctx = prepare(run, capture, cfg).context(cfg)
if ctx.split.cross_fitted:
    sys.exit(f"{capture}: not the captures {run} was fitted to; the study scores the run's own held-out views")
ext = eff.extend(ctx)
frozen = score(ctx, ext.prediction, ext.noise)
l1_base = frozen["l1_before"]


def gap_closed(l1: float) -> float:
    return (l1_base - l1) / (l1_base - floor)


res = {"run": str(run), "capture": capture, "effect": effect, "steps": steps, "l1_base": l1_base, "floor_l1": floor,
       "frozen": {"l1": frozen["l1_after"], "gap_closed": gap_closed(frozen["l1_after"])},
       "prepare_s": time.time() - t0}
print(json.dumps(res), flush=True)


def fine_tune(name: str, photos: np.ndarray) -> dict:
    """The run's material and light fine-tuned on *photos* (``[V, H, W, 3]`` linear; the
    training views are used), then the extension fitted again on the new model."""
    tmp = out / f"run-{name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    t = time.time()
    # the diagnosis's own fine-tune (a third of the material stage's learning rates)
    finetune_material(run, tmp, np.asarray(photos, np.float32), steps, dataset=capture)
    t_ft = time.time() - t
    t = time.time()
    ctx2 = prepare(tmp, capture, cfg).context(cfg)
    t_render = time.time() - t
    ext2 = eff.extend(ctx2)
    alone, with_ext = score(ctx, ctx2.base), score(ctx, ext2.prediction, ext2.noise)
    r = {"fine_tune_s": t_ft, "render_s": t_render,
         "model_alone": {"l1": alone["l1_after"], "gap_closed": gap_closed(alone["l1_after"])},
         "with_extension": {"l1": with_ext["l1_after"], "gap_closed": gap_closed(with_ext["l1_after"])}}
    print(name, json.dumps(r), flush=True)
    return r


res["fine_tuned_on_raw_photos"] = fine_tune("raw", ctx.buf.photo)
res["fine_tuned_on_corrected_photos"] = fine_tune("corrected", ctx.buf.photo - (ext.prediction - ctx.base))
(out / "result.json").write_text(json.dumps(res, indent=1))
print(json.dumps(res, indent=1))
