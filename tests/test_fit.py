"""Fitting geometry end to end on a tiny synthetic capture (16 views at 32x32)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest



def _tiny(iters: int):
    from invrender.presets import tiny

    cfg = tiny()
    cfg.fit = dataclasses.replace(cfg.fit, iters=iters)
    return cfg


def _chamfer_of_init(vs, cfg) -> float:
    """Chamfer-L1 (bounding radius units) of the network's initial sphere against gt."""
    import trimesh

    from invrender.geometry.mesh import extract_mesh, network_numpy_sdf
    from invrender.geometry.sdf import SDFNetwork
    from invrender.metrics import chamfer_l1, sample_surface

    v, f = extract_mesh(network_numpy_sdf(SDFNetwork(cfg.sdf)), 96, bound=1.0, lipschitz=2.0)
    gt = trimesh.load(vs.gt_dir / "mesh.ply", process=False)
    pa = sample_surface(vs.to_world(v), f, 50_000)
    pb = sample_surface(np.asarray(gt.vertices), np.asarray(gt.faces), 50_000, seed=1)
    radius = vs.scale_mat[0, 0]
    return chamfer_l1(pa, pb)["chamfer_l1"] / radius


def test_fit_reduces_chamfer_well_below_the_initial_sphere(blob_capture, blob_run):
    from invrender import load_dataset
    from invrender.optim.evaluate import evaluate

    run, m, cfg = blob_run
    assert m["iterations"] == 300
    for name in ["config.json", "meta.json", "mesh.ply", "metrics.json", "log.jsonl"]:
        assert (run / name).exists(), name
    meta = json.loads((run / "meta.json").read_text())
    assert meta["heldout_views"] == [0, 8] and len(meta["train_views"]) == 14
    r = evaluate(run, blob_capture, spp=1)
    vs = load_dataset(blob_capture)
    init = _chamfer_of_init(vs, cfg)
    assert r["chamfer_l1_radius"] < 0.4 * init, (r["chamfer_l1_radius"], init)
    assert r["mask_iou"] > 0.9 and r["psnr"] > 17.0  # a black render scores about 10 dB here
    # the mesh is in the dataset's world frame: it overlaps the ground truth's bounding box
    import trimesh

    fitted = trimesh.load(run / "mesh.ply", process=False)
    gt = trimesh.load(blob_capture / "gt" / "mesh.ply", process=False)
    assert np.allclose(fitted.bounds, gt.bounds, atol=0.1 * vs.scale_mat[0, 0])


def test_resume_continues_bit_for_bit(blob_capture, tmp_path):
    """With --deterministic, an interrupted and resumed run ends exactly where the
    uninterrupted one does (every parameter and Adam moment, bit for bit). A run killed
    after its last checkpoint had logged steps it redoes: its log.jsonl keeps each step once."""
    from invrender.optim.trainer import fit

    cfg = _tiny(30)
    cfg.fit = dataclasses.replace(cfg.fit, checkpoint_every=10, log_every=5, deterministic=True)
    fit(blob_capture, tmp_path / "straight", cfg, quiet=True)
    fit(blob_capture, tmp_path / "split", cfg, quiet=True, stop_at_iter=20)
    # as if killed at step 20 before its checkpoint was written, in the middle of a log line
    (tmp_path / "split" / "checkpoints" / "ckpt-0000020.npz").unlink()
    with open(tmp_path / "split" / "log.jsonl", "a") as fh:
        fh.write('{"iter": 2')
    fit(None, tmp_path / "split", resume=True, quiet=True)

    def steps(run):
        return [json.loads(line)["iter"] for line in (run / "log.jsonl").read_text().splitlines()]

    assert steps(tmp_path / "split") == steps(tmp_path / "straight") == [5, 10, 15, 20, 25, 30]
    a = np.load(tmp_path / "straight" / "checkpoints" / "ckpt-0000030.npz")
    b = np.load(tmp_path / "split" / "checkpoints" / "ckpt-0000030.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k
    # the Python API's step override applies to a new run too (it had applied only on resume)
    m = fit(blob_capture, tmp_path / "short", cfg, quiet=True, iters_override=10)
    assert m["iterations"] == 10
    assert json.loads((tmp_path / "short" / "config.json").read_text())["config"]["fit"]["iters"] == 10


def test_resume_turns_the_pose_refinement_on_and_refuses_options_that_would_change_the_run(blob_capture, tmp_path,
                                                                                           capsys):
    """``fit --resume --train-cameras`` refines the poses from the checkpoint on (it was
    silently ignored), starting the corrections at zero; ``--seed`` and the other options
    fixed when the run started are an error with --resume, not ignored."""
    from invrender.cli import main
    from invrender.optim.trainer import fit

    cfg = _tiny(20)
    cfg.fit = dataclasses.replace(cfg.fit, checkpoint_every=10)
    run = tmp_path / "run"
    fit(blob_capture, run, cfg, quiet=True, stop_at_iter=10)
    assert "param/cam/camera.omega" not in np.load(run / "checkpoints" / "ckpt-0000010.npz").files
    for flags in (["--seed", "3"], ["--preset", "fast"], ["--downscale", "2"]):
        assert main(["fit", "--out", str(run), "--resume", *flags, "--material-iters", "0", "--quiet"]) == 2
        assert f"{flags[0]} cannot change a run midway" in capsys.readouterr().err
    # another capture cannot go on with the run (its views would be split by position anew)
    other = tmp_path / "fewer-views"
    shutil.copytree(blob_capture, other)
    cams = dict(np.load(other / "cameras.npz"))
    np.savez(other / "cameras.npz", **{k: v for k, v in cams.items() if not k.endswith("_15")})
    for sub in ("image", "mask", "image_hdr"):
        for f in (other / sub).glob("0015.*"):
            f.unlink()
    assert main(["fit", str(other), "--out", str(run), "--resume", "--material-iters", "0", "--quiet"]) == 2
    assert "does not load as the dataset" in capsys.readouterr().err
    assert main(["fit", "--out", str(run), "--resume", "--train-cameras", "--material-iters", "0", "--quiet"]) == 0
    assert json.loads((run / "config.json").read_text())["config"]["fit"]["train_cameras"] is True
    first, last = (np.load(run / "checkpoints" / f"ckpt-00000{k}.npz") for k in (10, 20))
    n_train = len(json.loads((run / "meta.json").read_text())["train_views"])
    for name in ("omega", "tau"):
        moved = last[f"param/cam/camera.{name}"]
        assert moved.shape == (3 * n_train,) and 0 < np.abs(moved).max() < 0.1, name
    # it went on from the checkpoint: the networks' Adam moments carry on, they did not restart
    assert int(last["adam.t"]) == int(first["adam.t"]) + 10


def test_ctrl_c_in_the_geometry_stage_is_recorded_and_a_press_in_its_last_step_completes_it(blob_capture, tmp_path,
                                                                                            monkeypatch):
    """Ctrl-C stops the geometry after the step it came in (metrics ``"interrupted": true``,
    the loaders warn and say how to resume); a press during the last step still stops the
    run, but the stage ran to its end and is complete."""
    import os
    import signal

    import pytest

    from invrender import load_dataset
    from invrender.optim import trainer
    from invrender.optim.evaluate import load_run, stage_status

    presses_at = {}

    class CtrlCAt(trainer.Adam):
        def step(self, *args, **kwargs):
            super().step(*args, **kwargs)
            self.steps = getattr(self, "steps", 0) + 1
            if self.steps in presses_at:
                os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(trainer, "Adam", CtrlCAt)
    run = tmp_path / "run"
    presses_at[4] = 1
    with pytest.raises(KeyboardInterrupt):
        trainer.fit(blob_capture, run, _tiny(10), quiet=True)
    m = json.loads((run / "metrics.json").read_text())
    assert m["interrupted"] is True and m["iterations"] == 4 and stage_status(run) == {"geometry": "interrupted"}
    with pytest.warns(UserWarning, match=f"the geometry stage was stopped by Ctrl-C.*fit --resume --out {run}"):
        load_run(run, load_dataset(blob_capture))
    presses_at.clear()
    presses_at[6] = 1  # the resumed session's 6th step is the run's 10th and last
    with pytest.raises(KeyboardInterrupt):
        trainer.fit(None, run, resume=True, quiet=True)
    m = json.loads((run / "metrics.json").read_text())
    assert m["interrupted"] is False and m["iterations"] == 10 and stage_status(run) == {"geometry": "complete"}


def test_a_batch_no_ray_hits_stops_the_fit_saying_why_and_how_to_go_on(blob_capture, tmp_path, monkeypatch):
    """Parameters turned non-finite leave an SDF with no surface: the next batch has no hit,
    and the fit stops with an error that names the step, the parameters and the checkpoint
    to resume from (it was a ZeroDivisionError deep in the hash grid)."""
    import pytest

    from invrender.errors import InvRenderError
    from invrender.optim import trainer

    class PoisonAt3(trainer.Adam):
        def step(self, *args, **kwargs):
            super().step(*args, **kwargs)
            self.steps = getattr(self, "steps", 0) + 1
            if self.steps == 3:
                key = next(k for k in self.params if k.startswith("sdf/"))
                p = self.params[key]
                self.replace(key, p * float("nan"))

    monkeypatch.setattr(trainer, "Adam", PoisonAt3)
    cfg = _tiny(10)
    cfg.fit = dataclasses.replace(cfg.fit, checkpoint_every=2)
    run = tmp_path / "run"
    with pytest.raises(InvRenderError, match=r"step 4: none of the \d+ rays hits the SDF's surface: the parameters "
                                             r"sdf/.* are not finite; its last checkpoint is ckpt-0000002.npz: "
                                             r"`invrender fit --resume --out "):
        trainer.fit(blob_capture, run, cfg, quiet=True)


def test_cli_fit_and_eval(blob_capture, tmp_path, capsys):
    from invrender.cli import main

    run = tmp_path / "cli"
    assert main(["fit", str(blob_capture), "--out", str(run), "--preset", "tiny", "--iters", "20",
                 "--material-iters", "20", "--quiet"]) == 0
    assert main(["eval", str(run), str(blob_capture), "--spp", "1", "--json"]) == 0
    out = capsys.readouterr().out
    res = json.loads(out[out.index("{"):])
    assert {"chamfer_l1_radius", "psnr", "ssim", "mask_iou", "outline_offset_px", "normal_error_deg"} <= set(res)
    # refusing to overwrite a run, and a clear error for --resume without a run
    assert main(["fit", str(blob_capture), "--out", str(run), "--preset", "tiny", "--quiet"]) == 2
    assert main(["fit", "--out", str(tmp_path / "nothing"), "--resume"]) == 2
    assert "config.json not found" in capsys.readouterr().err
    # numbers out of range are refused before anything runs (they were tracebacks, or silently
    # a 0-step fit, a 2 x 2 fit, or ignored)
    for bad in (["--iters", "0"], ["--res", "2"], ["--seed", "-1"], ["--downscale", "0"], ["--minutes", "0"],
                ["--material-iters", "-5"]):
        assert main(["fit", str(blob_capture), "--out", str(tmp_path / "bad"), *bad, "--quiet"]) == 2, bad
        assert bad[0] in capsys.readouterr().err, bad
    assert not (tmp_path / "bad").exists()
    assert main(["eval", str(run), str(blob_capture), "--spp", "4", "--edge-spp", "2"]) == 2
    assert "--edge-spp 2" in capsys.readouterr().err
    import shutil

    # eval scores the run's own captures: another dataset (here the same photos with another
    # bounding sphere) is refused, it was scored silently
    other = tmp_path / "other"
    shutil.copytree(blob_capture, other)
    cams = dict(np.load(other / "cameras.npz"))
    for k in [k for k in cams if k.startswith("scale_mat")]:
        cams[k] = cams[k] * np.array([1.3, 1.3, 1.3, 1.0])[:, None]
    np.savez(other / "cameras.npz", **cams)
    assert main(["eval", str(run), str(other), "--spp", "1"]) == 2
    assert "does not load as the dataset" in capsys.readouterr().err
    # a cut-off config.json is an error naming it, not a JSONDecodeError

    cut = tmp_path / "cut"
    shutil.copytree(run, cut)
    (cut / "config.json").write_text((run / "config.json").read_text()[:40])
    assert main(["eval", str(cut), str(blob_capture), "--spp", "1"]) == 2
    assert f"{cut / 'config.json'}: unreadable JSON" in capsys.readouterr().err
    # a run stopped before its first checkpoint (Ctrl-C in the sphere pre-fit) resumes from step 0
    # (it was stuck: "not empty, use --resume", then "no checkpoint")
    early = tmp_path / "early"
    (early / "checkpoints").mkdir(parents=True)
    for name in ("config.json", "meta.json"):
        shutil.copy(run / name, early / name)
    assert main(["fit", "--out", str(early), "--resume", "--iters", "5", "--material-iters", "0", "--quiet"]) == 0
    assert "no checkpoint yet; starting the run from step 0" in capsys.readouterr().err
    assert json.loads((early / "metrics.json").read_text())["iterations"] == 5


def test_edge_supersampling_refines_only_silhouette_pixels(blob_capture, blob_run):
    """``edge_spp`` re-renders the silhouette band with more rays: the interior and the
    background are untouched, and the silhouette coverage comes closer to a dense render."""
    from scipy.ndimage import maximum_filter, minimum_filter

    from invrender import load_dataset
    from invrender.optim.evaluate import load_run

    run, _, _ = blob_run
    vs = load_dataset(blob_capture)
    _, model = load_run(run, vs)
    h, w = vs.resolution
    base = model.render_camera(vs.K[0], vs.c2w[0], h, w, spp=4)
    edge = model.render_camera(vs.K[0], vs.c2w[0], h, w, spp=4, edge_spp=16)
    dense = model.render_camera(vs.K[0], vs.c2w[0], h, w, spp=16)
    cov = base["hit"]
    band = ((cov > 0) & (cov < 1)) | (maximum_filter(cov, 3) != minimum_filter(cov, 3))
    assert 10 < band.sum() < 0.5 * h * w
    assert np.array_equal(edge["rgb_srgb"][~band], base["rgb_srgb"][~band])
    assert np.allclose(edge["hit"][band] * 16, np.round(edge["hit"][band] * 16), atol=1e-4)
    # same stratified 4x4 grid as the dense render on the band, so the same coverage there
    assert np.abs(edge["hit"][band] - dense["hit"][band]).max() < 1e-5
    assert np.abs(base["hit"] - dense["hit"]).sum() > np.abs(edge["hit"] - dense["hit"]).sum()


def test_a_render_whose_chunks_or_view_show_no_surface_comes_out_empty_there(blob_capture, blob_run):
    """Rays are rendered in chunks, and a chunk that no ray of hits (the rows above the
    object in a larger image) or a view with no object in it renders as background: it
    raised a ZeroDivisionError in the hash grid, then ``NoSurfaceHit``."""
    from invrender import load_dataset
    from invrender.camera.pinhole import CameraRig
    from invrender.optim.evaluate import load_run

    run, _, _ = blob_run
    vs = load_dataset(blob_capture)
    _, model = load_run(run, vs)
    h, w = vs.resolution
    rig = CameraRig(vs.K[0][None], vs.c2w[0][None])
    whole = model.render_view(0, h, w, rig=rig)
    rows = np.flatnonzero(whole["hit"].any(1))
    assert rows[0] >= 4, "the object must leave the top rows empty for this test"
    chunked = model.render_view(0, h, w, rig=rig, chunk=4 * w)  # the first chunk: 4 empty rows
    assert np.array_equal(chunked["hit"], whole["hit"])
    assert np.allclose(chunked["rgb_srgb"], whole["rgb_srgb"], atol=1e-6)
    away = vs.c2w[0].copy()
    away[:3, :3] = away[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # turned half round: the object behind it
    empty = model.render_camera(vs.K[0], away, h, w, spp=4, edge_spp=16)
    assert not empty["hit"].any() and not empty["rgb_srgb"].any()


def test_run_configs_written_before_a_model_field_load_with_the_old_model():
    """A run's config.json without ``renderer.reflection_frequencies`` predates it: it loads
    with 0, so its checkpoint's renderer weights keep their shape; new configs keep theirs."""
    from invrender.appearance.neural_renderer import NeuralRenderer
    from invrender.optim.trainer import RunConfig

    d = RunConfig().to_dict()
    assert d["renderer"]["reflection_frequencies"] > 0
    assert RunConfig.from_dict(d).renderer.reflection_frequencies == d["renderer"]["reflection_frequencies"]
    old = {k: dict(v) for k, v in d.items()}
    del old["renderer"]["reflection_frequencies"]
    cfg = RunConfig.from_dict(old)
    assert cfg.renderer.reflection_frequencies == 0
    assert "reflection_frequencies" not in old["renderer"]  # the caller's dict is not modified
    # the input width differs by the reflected direction's encoding and n.v
    new_in = NeuralRenderer(RunConfig().renderer, 16).mlp.weights[0].shape[1]
    old_in = NeuralRenderer(cfg.renderer, 16).mlp.weights[0].shape[1]
    assert new_in - old_in == 3 * (1 + 2 * d["renderer"]["reflection_frequencies"]) + 1
    # the mask loss's point on hits outside the mask: resumed old runs keep IDR's
    assert d["fit"]["mask_hit_point"] == "deepest"
    del old["fit"]["mask_hit_point"]
    assert RunConfig.from_dict(old).fit.mask_hit_point == "surface"


def test_rig_reprojection_error_ignores_the_whole_rigs_motion_and_reads_a_turned_camera():
    """The measure of refined cameras against true ones: 0 for the true rig moved as a whole
    (photos fix no such motion), and f theta px for one camera turned by theta, the others
    near 0."""
    from scipy.spatial.transform import Rotation

    from invrender.camera.pinhole import rig_reprojection_px

    n, f = 8, 100.0
    K = np.tile(np.array([[f, 0, 32.0], [0, f, 32.0], [0, 0, 1]]), (n, 1, 1))
    true = np.tile(np.eye(4), (n, 1, 1))
    for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        c = 3.0 * np.array([np.sin(a), 0.3 * np.cos(3 * a), -np.cos(a)])
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        true[k, :3, :3] = np.stack([x, np.cross(z, x), z], 1)
        true[k, :3, 3] = c
    Q = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    moved = true.copy()
    moved[:, :3, :3] = Q @ true[:, :3, :3]
    moved[:, :3, 3] = 1.7 * true[:, :3, 3] @ Q.T + np.array([0.4, -1.0, 2.0])
    assert np.abs(rig_reprojection_px(moved, true, K)).max() < 1e-6
    theta = 0.01
    turned = true.copy()
    turned[2, :3, :3] = true[2, :3, :3] @ Rotation.from_rotvec([0.0, theta, 0.0]).as_matrix()
    err = rig_reprojection_px(turned, true, K)
    print(np.round(err, 3), f * theta)
    assert abs(err[2] - f * theta) < 0.15 * f * theta and np.delete(err, 2).max() < 0.2 * f * theta


def test_pose_refinement_gauge_fix_removes_the_rigs_common_motion_and_keeps_each_views_own():
    """A refined rig = the written rig moved as a whole (scaled, rotated, shifted) plus
    small per-view errors: the gauge fix takes away exactly the whole-rig motion."""
    from scipy.spatial.transform import Rotation

    from invrender.camera.pinhole import remove_rig_motion

    rng = np.random.default_rng(0)
    n = 24
    dirs = rng.normal(size=(n, 3))
    centre = 3.0 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    R = np.stack([Rotation.random(random_state=i).as_matrix() for i in range(n)])
    own_w, own_t = rng.normal(scale=0.01, size=(n, 3)), rng.normal(scale=0.02, size=(n, 3))
    own_w -= own_w.mean(0)
    own_t -= own_t.mean(0)
    # the per-view errors, then the whole rig scaled by 1.03, turned 2 degrees, shifted
    R_own = R @ Rotation.from_rotvec(own_w).as_matrix()
    c_own = centre + own_t
    Q = Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.8, 0.0])).as_matrix()
    t = np.array([0.05, -0.02, 0.08])
    R_ref = Q @ R_own
    c_ref = 1.03 * c_own @ Q.T + t
    omega = Rotation.from_matrix(np.transpose(R, (0, 2, 1)) @ R_ref).as_rotvec()
    omega_new, tau_new, removed = remove_rig_motion(R, centre, omega, c_ref - centre, reach=3.0)
    assert removed["scale"] == pytest.approx(1 / 1.03, rel=2e-3)
    # the per-view turns (0.57 degrees each) average to about 0.1 degrees in the world frame
    assert removed["rotation_deg"] == pytest.approx(2.0, abs=0.3)
    # what is left does not depend on the whole-rig motion: the same as from the per-view
    # errors alone (to 1 % of their size: the orientation term is not scaled with the rig),
    # which keep most of their size
    omega_own, tau_own, _ = remove_rig_motion(R, centre, own_w, own_t, reach=3.0)
    assert np.abs(tau_new - tau_own).max() < 0.01 * np.abs(own_t).max()
    assert np.abs(omega_new - omega_own).max() < 0.01 * np.abs(own_w).max()
    assert np.linalg.norm(tau_own) > 0.7 * np.linalg.norm(own_t)
    # and applying the fix again removes (next to) nothing
    _, _, again = remove_rig_motion(R, centre, omega_new, tau_new, reach=3.0)
    assert again["scale"] == pytest.approx(1.0, abs=1e-6) and again["rotation_deg"] < 0.01


def test_camera_refinement_recovers_perturbed_poses(tmp_path):
    """``fit.train_cameras`` on the synthetic ``pose_error`` effect (cameras written with
    about 2 degrees of error): the refined cameras reproject the true surface much closer to
    where the true cameras do than the written ones."""
    import trimesh

    from invrender import load_dataset, synth
    from invrender.data.viewset import project_points
    from invrender.optim.evaluate import load_run
    from invrender.optim.trainer import fit
    from invrender.synthetic.spec import load_scene_spec

    from conftest import REPO

    spec = load_scene_spec(REPO / "scenes" / "blob.toml")
    spec.render = dataclasses.replace(spec.render, aov_spp=4, effect_spp=16)
    spec.object = dataclasses.replace(spec.object, mesh_resolution=96)
    data = tmp_path / "posed"
    synth(spec, data, views=16, res=32, spp=32, effects=["pose_error=2.0"], quiet=True)
    cfg = _tiny(400)
    # 400 steps: the rate a short schedule needs (the default, 1e-4, is for 3000 steps)
    cfg.fit = dataclasses.replace(cfg.fit, train_cameras=True, camera_lr=1e-3)
    cfg.data = dataclasses.replace(cfg.data, holdout_every=0)
    fit(data, tmp_path / "run", cfg, quiet=True)
    vs = load_dataset(data)
    _, model = load_run(tmp_path / "run", vs)
    meta = json.loads((data / "gt" / "scene.json").read_text())
    S_inv = np.linalg.inv(vs.scale_mat)
    c2w_true = np.array([S_inv @ np.array(c) for c in meta["c2w_true"]])
    for c in c2w_true:
        c[:3, :3] /= np.cbrt(np.linalg.det(c[:3, :3]))
    pts = vs.to_normalized(np.asarray(trimesh.load(data / "gt" / "mesh.ply", process=False).vertices))[::20]

    def reprojection_px(c2w):
        return np.mean([np.linalg.norm(project_points(pts, vs.K[v], np.linalg.inv(c2w[v]))[0]
                                       - project_points(pts, vs.K[v], np.linalg.inv(c2w_true[v]))[0], axis=1).mean()
                        for v in range(vs.n_views)])

    written, refined = reprojection_px(vs.c2w), reprojection_px(model.rig.corrected_c2w())
    print(f"reprojection error: written {written:.3f} px, refined {refined:.3f} px")
    assert written > 0.5  # the effect moved the cameras
    assert refined < 0.6 * written, (written, refined)

    # the fit removed the rig's common motion: fixing the gauge again takes out next to nothing
    _, _, left = model.rig.fix_gauge(np.array(model.rig.omega), np.array(model.rig.tau))
    assert abs(left["scale"] - 1.0) < 1e-4 and left["rotation_deg"] < 0.01, left
    logged = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all("camera_gauge_removed" in rec for rec in logged)

    # the diagnosis renders the training views through the refined cameras, as the fit saw
    # them, and another capture of the object through its own written ones
    from invrender.diagnose.buffers import with_fitted_poses

    train = list(range(vs.n_views))
    assert reprojection_px(with_fitted_poses(tmp_path / "run", vs, train, model).c2w) == pytest.approx(refined, rel=1e-6)
    other = dataclasses.replace(vs, root=tmp_path / "another-capture")
    assert with_fitted_poses(tmp_path / "run", other, train, model).c2w is other.c2w


def test_a_run_records_the_views_it_read_so_every_later_command_reads_them_again(tmp_path, monkeypatch):
    """LLFF: the factor the loader picked (the smallest with masks) is written into the run's
    config.json, so a later loader default cannot switch folders under the run; NeRF: the
    split given is kept. Bad values are errors naming the [data] field."""
    from data_fixtures import make_scene, write_llff, write_nerf
    from invrender.errors import InvRenderError
    from invrender.optim import trainer
    from invrender.optim.trainer import DataConfig, RunConfig

    scene = make_scene()
    llff = write_llff(tmp_path / "llff", scene, factor=2)
    nerf = write_nerf(tmp_path / "nerf", scene, "train", views=[0, 1, 2, 3])
    write_nerf(nerf, scene, "test", views=[4, 5])
    assert DataConfig(split="test").load(nerf).view_ids == [4, 5]
    assert DataConfig().load(nerf).view_ids == [0, 1, 2, 3]
    with pytest.raises(InvRenderError, match=r"\[data\] split = 'tset'"):
        DataConfig(split="tset")
    with pytest.raises(InvRenderError, match=r"\[data\] factor = -1"):
        RunConfig.from_dict({"data": {"factor": -1}})
    with pytest.raises(InvRenderError, match="images_8.*available factors: 2"):
        DataConfig(factor=8).load(llff)

    class Stop(Exception):
        pass

    def stop(*a, **k):  # the first step after the run files are written: the data pyramid
        raise Stop

    monkeypatch.setattr(trainer, "_Level", stop)
    for root, data, want in ((llff, DataConfig(), (2, "train")), (nerf, DataConfig(split="test"), (0, "test"))):
        run = tmp_path / f"run-{root.name}"
        with pytest.raises(Stop):
            trainer.fit(root, run, dataclasses.replace(_tiny(1), data=data), quiet=True)
        saved = RunConfig.from_dict(json.loads((run / "config.json").read_text())["config"])
        assert (saved.data.factor, saved.data.split) == want
        assert saved.data.load(root).n_views == (6 if root == llff else 2)
