"""The NeuS warm-up experiment of the twenty-ninth session (not kept): a geometry fit of the
`bowl`'s clean capture whose first WARM steps are volume-rendered, stopped after them.

    python scripts/volume_warmup_probe.py OUT WARM ITERS S0,S1 VIEWS(0|1) [CAPTURE]
"""
import dataclasses, sys, time
import invrender  # noqa
from invrender.presets import preset
from invrender.optim.trainer import fit
out, warm, iters, sharp, views = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5] == "1"
stop = warm
s0, s1 = (float(v) for v in sharp.split(","))
cfg = preset("fast")
cfg = dataclasses.replace(cfg, fit=dataclasses.replace(cfg.fit, iters=iters, volume_warmup=warm,
                                                       volume_sharpness=(s0, s1), volume_view_inputs=views))
t = time.time()
m = fit(sys.argv[6] if len(sys.argv) > 6 else "runs/s25/bowl-clean-s100", out, cfg, quiet=False, stop_at_iter=stop)
print("fit s", time.time() - t, "first volume step", m["first_volume_step_seconds"], "first step", m["first_step_seconds"])
