"""Camera refinement (IDR's --train_cameras) on the synthetic pose_error effect."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from conftest import REPO


def _aligned_rotation_errors(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Per-view rotation error (degrees) after removing the best global rotation
    (refinement is defined up to a rigid motion of the whole scene)."""
    from scipy.spatial.transform import Rotation

    rel = Rotation.from_matrix(R_true @ np.transpose(R_est, (0, 2, 1)))
    G = rel.mean()  # the global rotation that best maps estimates onto the truth
    err = (G.inv() * rel).magnitude()
    return np.degrees(err)


def test_camera_refinement_reduces_pose_error(tmp_path):
    from invrender import load_dataset, synth
    from invrender.optim.trainer import fit
    from invrender.presets import tiny
    from invrender.synthetic.spec import load_scene_spec

    spec = load_scene_spec(REPO / "scenes" / "blob.toml")
    spec.render = dataclasses.replace(spec.render, aov_spp=4, effect_spp=32)
    spec.object = dataclasses.replace(spec.object, mesh_resolution=96)
    data = tmp_path / "posed"
    synth(spec, data, views=16, res=48, spp=32, effects=["pose_error=2.0"], quiet=True)
    meta = json.loads((data / "gt" / "scene.json").read_text())
    R_true = np.array(meta["c2w_true"])[:, :3, :3]
    R_written = np.array(meta["c2w_written"])[:, :3, :3]

    cfg = tiny()
    cfg.fit = dataclasses.replace(cfg.fit, iters=400, train_cameras=True, camera_lr=2e-3)
    cfg.data = dataclasses.replace(cfg.data, holdout_every=0)  # refine every camera
    run = tmp_path / "run"
    fit(data, run, cfg, quiet=True)

    from invrender.optim.evaluate import load_run

    vs = load_dataset(data)
    _, model = load_run(run, vs)
    R_fit = model.rig.corrected_c2w()[:, :3, :3]
    before = _aligned_rotation_errors(R_written, R_true)
    after = _aligned_rotation_errors(R_fit, R_true)
    assert before.mean() > 1.5  # the effect is there: ~2 degrees per view
    assert after.mean() < 0.7 * before.mean(), (before.mean(), after.mean())
