"""Camera refinement (`--train-cameras`) on the synthetic `pose_error` effect.

    python scripts/bench_cameras.py CAMERA_LR ITERS

Synthesises (once) the blob scene with `pose_error=2.0` (16 views at 48x48) into
/tmp/cam/posed, fits the tiny preset on every view with camera refinement at CAMERA_LR
(0: no refinement) for ITERS steps, and prints the mean reprojection error of the true
surface and the mean rotation error of the cameras: as written in the dataset, as
estimated, and as estimated after removing the best rigid motion of the whole rig (the
gauge, which the photos cannot fix).
"""
import dataclasses, json, sys, time
import numpy as np
import invrender  # noqa: F401
from invrender import load_dataset, synth
from invrender.optim.trainer import fit
from invrender.presets import tiny
from invrender.synthetic.spec import load_scene_spec
from invrender.data.viewset import project_points
from invrender.optim.evaluate import load_run
import trimesh

lr = float(sys.argv[1])
iters = int(sys.argv[2])
out = f"/tmp/cam/run-{lr}-{iters}"
data = "/tmp/cam/posed"
import os
if not os.path.exists(data):
    spec = load_scene_spec("scenes/blob.toml")
    spec.render = dataclasses.replace(spec.render, aov_spp=4, effect_spp=32)
    spec.object = dataclasses.replace(spec.object, mesh_resolution=96)
    synth(spec, data, views=16, res=48, spp=32, effects=["pose_error=2.0"], quiet=True)
meta = json.loads(open(data + "/gt/scene.json").read())
cfg = tiny()
cfg.fit = dataclasses.replace(cfg.fit, iters=iters, train_cameras=lr > 0, camera_lr=max(lr, 1e-6))
cfg.data = dataclasses.replace(cfg.data, holdout_every=0)
import shutil

shutil.rmtree(out, ignore_errors=True)
t = time.time()
fit(data, out, cfg, quiet=True)
print("fit", round(time.time() - t, 1))
vs = load_dataset(data)
_, model = load_run(out, vs)
pts = vs.to_normalized(np.asarray(trimesh.load(data + "/gt/mesh.ply", process=False).vertices))[::20]
S_inv = np.linalg.inv(vs.scale_mat)
c2w_true = np.array([S_inv @ np.array(c) for c in meta["c2w_true"]])
for c in c2w_true:
    c[:3, :3] /= np.cbrt(np.linalg.det(c[:3, :3]))
est = model.rig.corrected_c2w() if lr > 0 else vs.c2w

def reproj(c2w_est):
    return np.array([np.linalg.norm(project_points(pts, vs.K[v], np.linalg.inv(c2w_est[v]))[0] - project_points(pts, vs.K[v], np.linalg.inv(c2w_true[v]))[0], axis=1).mean() for v in range(len(c2w_true))])

def rot_err(a, b):
    return np.array([np.degrees(np.arccos(np.clip((np.trace(a[v][:3, :3].T @ b[v][:3, :3]) - 1) / 2, -1, 1))) for v in range(len(a))])

print("written vs true: reproj %.3f px, rot %.3f deg" % (reproj(vs.c2w).mean(), rot_err(vs.c2w, c2w_true).mean()))
print("estimated vs true: reproj %.3f px, rot %.3f deg" % (reproj(est).mean(), rot_err(est, c2w_true).mean()))
# remove the gauge: the best rigid motion mapping estimated centres/rotations onto the true ones
C_e = est[:, :3, 3]
C_t = c2w_true[:, :3, 3]
me, mt = C_e.mean(0), C_t.mean(0)
H = (C_e - me).T @ (C_t - mt)
U, S, Vt = np.linalg.svd(H)
D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
R = Vt.T @ D @ U.T
T = np.eye(4)
T[:3, :3] = R
T[:3, 3] = mt - R @ me
al = np.array([T @ c for c in est])
print("estimated, gauge-aligned: reproj %.3f px, rot %.3f deg" % (reproj(al).mean(), rot_err(al, c2w_true).mean()))
