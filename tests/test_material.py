"""The material-and-light stage on the tiny blob run: it fits, recovers the albedo pattern
up to scale, writes the light, and runs from the CLI."""

import dataclasses
import json
import shutil

import numpy as np

import invrender  # noqa: F401


def test_material_stage_fits_and_recovers_albedo(blob_material_run, blob_capture, knot_capture, tmp_path):
    from invrender.cli import main
    from invrender.data.image_io import read_exr
    from invrender.light.sg import SGLobes
    from invrender.optim.evaluate import evaluate
    from invrender.optim.material import evaluate_material

    src, m = blob_material_run
    run = tmp_path / "blob"
    shutil.copytree(src, run)
    hist = m["history"]
    assert hist[-1]["rgb"] < 0.6 * hist[0]["rgb"], (hist[0], hist[-1])
    lobes = SGLobes.from_array(np.load(run / "light_sg.npy"))
    assert lobes.count == 32 and np.all(np.isfinite(lobes.amplitude))
    env = read_exr(run / "envmap.exr")
    assert env.shape == (256, 512, 3) and env.min() >= 0
    ev = evaluate_material(run, blob_capture, spp=1)
    base = evaluate(run, blob_capture, spp=1, quiet=True)
    # the physical model explains held-out photos at least as well as the neural renderer
    # (measured: 26.0 vs 20.1 dB in the mask), and the checkered albedo shows through
    # (measured correlation 0.34 on this tiny, 11-degree-normal-error geometry; 0.69 on the
    # default scene, docs/benchmarks.md)
    assert ev["psnr_masked"] > base["psnr_masked"] - 1.0, (ev, base)
    assert ev["albedo_correlation"] > 0.2, ev
    assert ev["albedo_psnr_aligned"] > ev["albedo_psnr_raw"] - 1e-6
    assert 0.0 <= ev["roughness_mae"] < 0.6
    saved = json.loads((run / "material_eval.json").read_text())
    assert saved["albedo_psnr_aligned"] == ev["albedo_psnr_aligned"]
    # ground truth without roughness maps, and a uniform true albedo (no pattern to correlate):
    # those metrics are left out or None, not a missing-file error after the renders or a NaN
    from invrender.data.image_io import write_exr

    partial = tmp_path / "partial-gt"
    shutil.copytree(blob_capture, partial)
    shutil.rmtree(partial / "gt" / "roughness")
    for f in (partial / "gt" / "albedo").glob("*.exr"):
        write_exr(f, np.full(read_exr(f).shape, 0.5, np.float32))
    ev2 = evaluate_material(run, partial, spp=1)
    assert "roughness_mae" not in ev2 and ev2["albedo_correlation"] is None and np.isfinite(ev2["albedo_psnr_raw"])
    assert json.loads((run / "material_eval.json").read_text())["albedo_correlation"] is None
    # the CLI resumes at the stage
    assert main(["fit", str(blob_capture), "--out", str(run), "--stage", "material", "--iters", "5", "--quiet"]) == 0
    # ... and the rerun replaces the stage: its checkpoint is the one the loaders see
    assert [p.name for p in (run / "checkpoints").glob("material-*.npz")] == ["material-0000005.npz"]
    assert main(["fit", str(blob_capture), "--out", str(run), "--stage", "bogus", "--quiet"]) == 2
    assert main(["fit", str(blob_capture), "--out", str(run), "--stage", "material", "--specular-model", "phong",
                 "--quiet"]) == 2

    # relighting the fitted asset under a new environment, with AOVs
    from invrender.data import load_dataset
    from invrender.data.image_io import read_exr_channels, write_exr
    from invrender.light.sg import initial_lobes, lobes_to_envmap

    env_path = tmp_path / "env.exr"
    lobes = initial_lobes(8, radiance=0.3, overlap=1.0)
    lobes = SGLobes(lobes.axis, lobes.sharpness, lobes.amplitude * np.linspace(0.2, 3.0, 8)[:, None])
    write_exr(env_path, lobes_to_envmap(lobes, 32, 64))
    out = tmp_path / "relit"
    assert main(["relight", str(run), "--envmap", str(env_path), "--out", str(out), "--spp", "4",
                 "--views", "0,1", "--quiet"]) == 0
    ch = read_exr_channels(out / "0001.exr")
    for name in ["R", "G", "B", "albedo.R", "albedo.G", "albedo.B", "roughness", "metallic",
                 "normal.X", "normal.Y", "normal.Z", "depth"]:
        assert name in ch and np.isfinite(ch[name]).all(), name
    assert (out / "0001.png").exists() and not (out / "0002.exr").exists()
    vs = load_dataset(blob_capture)
    covered = ch["A"] > 0.5
    inter = (covered & vs.masks[1]).sum() / max(1, (covered | vs.masks[1]).sum())
    assert inter > 0.85, inter
    assert ch["R"][covered].mean() > 0.01
    n = np.stack([ch["normal.X"], ch["normal.Y"], ch["normal.Z"]], -1)[covered]
    assert np.abs(np.linalg.norm(n, axis=-1) - 1).mean() < 0.05
    # other cameras in the same frame are fine; a dataset in another frame is refused
    out2 = tmp_path / "relit-cams"
    assert main(["relight", str(run), "--envmap", str(env_path), "--out", str(out2), "--views", "2", "--spp", "2",
                 "--cameras", str(blob_capture), "--quiet"]) == 0
    assert (out2 / "0002.exr").exists()
    assert main(["relight", str(run), "--envmap", str(env_path), "--out", str(out2), "--views", "0",
                 "--cameras", str(knot_capture), "--quiet"]) == 2
    assert main(["relight", str(run), "--envmap", str(tmp_path / "missing.exr"), "--out", str(out)]) == 2
    assert main(["relight", str(run), "--envmap", str(env_path), "--out", str(out), "--views", "99"]) == 2


def test_joint_fine_tune_writes_loadable_checkpoints(blob_material_run, blob_capture, tmp_path):
    """The joint stage moves the geometry and the material, and leaves checkpoints that
    every loader (eval, relight) picks up."""
    from invrender.cli import main
    from invrender.optim.evaluate import read_run_config
    from invrender.optim.material import JointFitConfig, fit_joint

    src, _ = blob_material_run
    run = tmp_path / "blob"
    shutil.copytree(src, run)
    geo_before = sorted((run / "checkpoints").glob("ckpt-*.npz"))[-1]
    mat_before = sorted((run / "checkpoints").glob("material-*.npz"))[-1]
    m = fit_joint(run, blob_capture, JointFitConfig(iters=30, batch_rays=1024, log_every=10), quiet=True)
    assert len(m["history"]) == 3 and all(np.isfinite(h["loss"]) for h in m["history"])
    geo_after = sorted((run / "checkpoints").glob("ckpt-*.npz"))[-1]
    mat_after = sorted((run / "checkpoints").glob("material-*.npz"))[-1]
    assert geo_after != geo_before and mat_after != mat_before
    a, b = np.load(geo_before), np.load(geo_after)
    moved = [k for k in a.files if k.startswith("param/sdf/") and not np.array_equal(a[k], b[k])]
    assert moved, "the SDF did not change"
    assert all(np.array_equal(a[k], b[k]) for k in a.files if k.startswith("param/renderer/"))
    assert int(b["iteration"]) == int(a["iteration"]) + 30
    assert read_run_config(run).fit.iters > 0
    assert main(["eval", str(run), str(blob_capture), "--spp", "1"]) == 0


def test_public_api_resolves():
    import invrender

    for name in invrender.__all__:
        assert getattr(invrender, name) is not None, name
    assert invrender.relight.__module__ == "invrender.export.relight"


def test_material_config_names_its_specular_shading(blob_material_run, tmp_path):
    """A run records how its SG shading weighted the specular lobe and is rendered the same
    way: the default product form, the split sum when fitted with ``--specular-model
    split_sum``, the product form for runs written before the key, and a value that is
    neither is refused naming the file."""
    import pytest

    from invrender.cli import main
    from invrender.errors import InvRenderError
    from invrender.optim.material import load_material, run_views_and_geometry

    src, _ = blob_material_run
    run = tmp_path / "blob"
    shutil.copytree(src, run)
    path = run / "material_config.json"
    assert json.loads(path.read_text())["specular_model"] == "sg_product"
    capture = json.loads((run / "config.json").read_text())["dataset"]
    assert main(["fit", capture, "--out", str(run), "--stage", "material", "--iters", "3",
                 "--specular-model", "split_sum", "--quiet"]) == 0
    raw = json.loads(path.read_text())
    assert raw["specular_model"] == "split_sum"
    model = run_views_and_geometry(run)[-1]
    assert load_material(run, model)[1].specular_model == "split_sum"
    del raw["specular_model"]
    path.write_text(json.dumps(raw))
    assert load_material(run, model)[1].specular_model == "sg_product"
    path.write_text(json.dumps({**raw, "specular_model": "phong"}))
    with pytest.raises(InvRenderError, match="material_config.json: specular_model 'phong'"):
        load_material(run, model)


def test_ctrl_c_ends_the_material_and_joint_stages_cleanly(blob_material_run, blob_capture, tmp_path, monkeypatch,
                                                           capsys):
    """Ctrl-C in the material (or joint) stage finishes the step, writes a stage that every
    loader reads for the steps done, marks it interrupted and exits 130; pressed before the
    first step, it leaves the run exactly as it was; pressed twice, it aborts at once and
    still leaves a loadable run."""
    import os
    import signal

    import pytest

    from invrender.cli import main
    from invrender.optim import material
    from invrender.optim.material import (JointFitConfig, MaterialFitConfig, fit_joint, fit_material,
                                          material_stage_complete)

    src, _ = blob_material_run
    run = tmp_path / "blob"
    shutil.copytree(src, run)
    handler_before = signal.getsignal(signal.SIGINT)
    mc = MaterialFitConfig(iters=50, batch_rays=1024, lobes=32, log_every=20)
    jc = JointFitConfig(iters=30, batch_rays=1024, log_every=10)

    def files():
        return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}

    # before the first step (during the shadow table): nothing changes
    real_table = material._visibility_table

    def table_then_ctrl_c(*args, **kwargs):
        table = real_table(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)
        return table

    monkeypatch.setattr(material, "_visibility_table", table_then_ctrl_c)
    before = files()
    for stage in (lambda: fit_material(run, blob_capture, mc, quiet=True),
                  lambda: fit_joint(run, blob_capture, jc, quiet=True)):
        with pytest.raises(KeyboardInterrupt):
            stage()
        assert files() == before
        assert signal.getsignal(signal.SIGINT) is handler_before
    assert material_stage_complete(run)
    monkeypatch.setattr(material, "_visibility_table", real_table)

    presses_at = {}

    class CtrlCAt(material.Adam):
        def step(self, *args, **kwargs):
            super().step(*args, **kwargs)
            self.steps = getattr(self, "steps", 0) + 1
            for _ in range(presses_at.get(self.steps, 0)):
                os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(material, "Adam", CtrlCAt)
    # one press at step 3, through the CLI: a 3-step stage, exit 130
    presses_at.update({3: 1})
    capsys.readouterr()
    assert main(["fit", "--out", str(run), "--stage", "material", "--iters", "50", "--quiet"]) == 130
    assert "Ctrl-C again to abort" in capsys.readouterr().err
    assert [p.name for p in (run / "checkpoints").glob("material-*.npz")] == ["material-0000003.npz"]
    m = json.loads((run / "material_metrics.json").read_text())
    assert m["interrupted"] is True and m["iterations"] == 3
    assert json.loads((run / "material_config.json").read_text())["iters"] == 50
    assert (run / "material_log.jsonl").read_text() == ""  # the earlier stage's log is gone, none logged yet
    assert not material_stage_complete(run)
    assert signal.getsignal(signal.SIGINT) is handler_before
    assert main(["eval", str(run), str(blob_capture), "--spp", "1"]) == 0
    warned = capsys.readouterr().err  # the loaders say the stage was stopped, and how to finish it
    assert "the material stage was stopped by Ctrl-C" in warned and "--stage material" in warned

    # two presses at step 5: aborted there, but the first step's checkpoint keeps the run loadable
    presses_at.clear()
    presses_at.update({5: 2})
    with pytest.raises(KeyboardInterrupt):
        fit_material(run, blob_capture, mc, quiet=True)
    assert [p.name for p in (run / "checkpoints").glob("material-*.npz")] == ["material-0000001.npz"]
    assert not (run / "material_metrics.json").exists() and not material_stage_complete(run)
    assert signal.getsignal(signal.SIGINT) is handler_before
    assert main(["eval", str(run), str(blob_capture), "--spp", "1"]) == 0

    # the joint fine-tune, one press at step 3
    presses_at.clear()
    presses_at.update({3: 1})
    geo_before = int(np.load(sorted((run / "checkpoints").glob("ckpt-*.npz"))[-1])["iteration"])
    with pytest.raises(KeyboardInterrupt):
        fit_joint(run, blob_capture, jc, quiet=True)
    geo_after = np.load(sorted((run / "checkpoints").glob("ckpt-*.npz"))[-1])
    assert int(geo_after["iteration"]) == geo_before + 3
    assert sorted(p.name for p in (run / "checkpoints").glob("material-*.npz"))[-1] == "material-0000004.npz"
    joint = json.loads((run / "joint_metrics.json").read_text())
    assert joint["interrupted"] is True and joint["iterations"] == 3 and joint["iters_planned"] == 30
    assert signal.getsignal(signal.SIGINT) is handler_before
    capsys.readouterr()
    assert main(["eval", str(run), str(blob_capture), "--spp", "1"]) == 0
    assert f"--out {run} --stage joint --iters 27`" in capsys.readouterr().err

    # pressed during the last step: the stage ran to its end and is complete, and the run still stops
    presses_at.clear()
    presses_at.update({4: 1})
    with pytest.raises(KeyboardInterrupt):
        fit_material(run, blob_capture, MaterialFitConfig(iters=4, batch_rays=1024, lobes=32, log_every=2), quiet=True)
    m = json.loads((run / "material_metrics.json").read_text())
    assert m["interrupted"] is False and m["iterations"] == 4 and material_stage_complete(run)


def test_finetune_material_refits_a_copy_of_the_run_to_the_photos_given(blob_material_run, blob_capture, tmp_path):
    """The diagnosis's brief fine-tune: a copy of the run whose material and light start
    from the run's and follow the photos given (here 1.5 times brighter: the light's energy
    rises); the run itself is untouched."""
    import pytest

    from invrender import load_dataset
    from invrender.errors import InvRenderError
    from invrender.optim.material import finetune_material, load_material, run_views_and_geometry

    run, _ = blob_material_run
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").glob("material-*.npz")}
    vs = load_dataset(blob_capture)
    copy = tmp_path / "copy"
    m = finetune_material(run, copy, vs.images * 1.5, 30, lr_factor=3.0, dataset=blob_capture)
    assert m["iterations"] == 30 and not m["interrupted"]
    assert {p.name: p.read_bytes() for p in (run / "checkpoints").glob("material-*.npz")} == before

    def energy(r):
        _, phys = load_material(r, run_views_and_geometry(r, blob_capture)[4], warn=())
        lobes = phys.light.lobes()
        return float((lobes.amplitude / lobes.sharpness[:, None]).sum())

    psnr = [h["psnr_batch"] for h in m["history"]]
    print(f"light energy: run {energy(run):.3f}, fine-tuned to 1.5x photos {energy(copy):.3f}; batch PSNR {psnr}")
    assert energy(copy) > energy(run) and psnr[-1] > psnr[0] + 1.0
    with pytest.raises(InvRenderError, match="exists"):
        finetune_material(run, copy, vs.images, 1, dataset=blob_capture)
    with pytest.raises(InvRenderError, match="photos of shape"):
        finetune_material(run, tmp_path / "other", vs.images[:2], 1, dataset=blob_capture)


def test_finetune_poses_goes_on_from_the_runs_geometry_with_its_cameras_refined(blob_material_run, blob_capture,
                                                                                tmp_path):
    """The diagnosis's fine-tune of a ``pose_error`` verdict: a copy of the run whose
    geometry stage goes on from its last checkpoint for the steps given, with the training
    poses refined at the rate given (from zero corrections: the run refined none), its
    material copied as it was; the run itself is untouched, and the copy is loaded through
    its refined poses."""
    import pytest

    from invrender.diagnose.buffers import load_fitted_run
    from invrender.errors import InvRenderError
    from invrender.optim.trainer import finetune_poses

    run, _ = blob_material_run
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").glob("*.npz")}
    config_before = (run / "config.json").read_text()
    last = sorted((run / "checkpoints").glob("ckpt-*.npz"))[-1]
    start = int(np.load(last)["iteration"])
    assert "param/cam/camera.omega" not in np.load(last)
    copy = tmp_path / "copy"
    m = finetune_poses(run, copy, 20, camera_lr=3e-3)
    assert m["iterations"] == start + 20 and not m["interrupted"]
    assert sorted(p.name for p in (copy / "checkpoints").glob("ckpt-*.npz")) == [last.name, f"ckpt-{start + 20:07d}.npz"]
    state = np.load(copy / "checkpoints" / f"ckpt-{start + 20:07d}.npz")
    n_train = len(json.loads((run / "meta.json").read_text())["train_views"])
    omega, tau = state["param/cam/camera.omega"], state["param/cam/camera.tau"]
    print(f"after 20 steps: |omega| max {np.abs(omega).max():.2e} rad, |tau| max {np.abs(tau).max():.2e}")
    assert omega.shape == tau.shape == (3 * n_train,) and np.abs(omega).max() > 0 and np.abs(tau).max() > 0
    fit_cfg = json.loads((copy / "config.json").read_text())["config"]["fit"]
    assert fit_cfg["train_cameras"] and fit_cfg["camera_lr"] == 3e-3
    for p in (run / "checkpoints").glob("material-*.npz"):  # the material as fitted, to be fine-tuned next
        assert (copy / "checkpoints" / p.name).read_bytes() == p.read_bytes()
    assert {p.name: p.read_bytes() for p in (run / "checkpoints").glob("*.npz")} == before
    assert (run / "config.json").read_text() == config_before
    assert load_fitted_run(copy, blob_capture).training_poses == "refined"
    with pytest.raises(InvRenderError, match="exists"):
        finetune_poses(run, copy, 1)
    with pytest.raises(InvRenderError, match="at least one step"):
        finetune_poses(run, tmp_path / "other", 0)


def test_refit_with_cameras_fits_the_captures_again_with_the_training_poses_refined(blob_material_run, blob_capture,
                                                                                  tmp_path):
    """The diagnosis's refit of a ``pose_error`` verdict: a new run of the captures the run
    was fitted to, with the run's configuration but the geometry steps and camera rate
    given and the training poses refined, then its material stage with the run's material
    configuration for the steps given; the run itself is untouched, and the new one is
    loaded through its refined poses."""
    import pytest

    from invrender.diagnose.buffers import load_fitted_run
    from invrender.errors import InvRenderError
    from invrender.optim.material import material_config_of
    from invrender.optim.trainer import refit_with_cameras

    run, _ = blob_material_run
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").glob("*.npz")}
    new = tmp_path / "refit"
    m = refit_with_cameras(run, new, 30, camera_lr=2e-3, material_iters=5, dataset=blob_capture)
    assert m["geometry"]["iterations"] == 30 and m["material"]["iterations"] == 5
    saved, fitted_with = (json.loads((r / "config.json").read_text()) for r in (new, run))
    assert saved["config"]["fit"] == {**fitted_with["config"]["fit"], "iters": 30, "train_cameras": True,
                                      "camera_lr": 2e-3}
    assert {k: v for k, v in saved["config"].items() if k != "fit"} == \
        {k: v for k, v in fitted_with["config"].items() if k != "fit"}
    mc_new, mc_run = material_config_of(new), material_config_of(run)
    assert mc_new.iters == 5 and dataclasses.replace(mc_new, iters=mc_run.iters) == mc_run
    state = np.load(sorted((new / "checkpoints").glob("ckpt-*.npz"))[-1])
    print(f"after 30 steps: |omega| max {np.abs(state['param/cam/camera.omega']).max():.2e} rad")
    assert np.abs(state["param/cam/camera.omega"]).max() > 0 and np.abs(state["param/cam/camera.tau"]).max() > 0
    assert {p.name: p.read_bytes() for p in (run / "checkpoints").glob("*.npz")} == before
    assert load_fitted_run(new, blob_capture).training_poses == "refined"
    with pytest.raises(InvRenderError, match="exists"):
        refit_with_cameras(run, new, 1)
    with pytest.raises(InvRenderError, match="at least one geometry and one material step"):
        refit_with_cameras(run, tmp_path / "other", 10, material_iters=0)


def test_ctrl_c_cuts_the_shadow_table_short(blob_material_run, blob_capture, monkeypatch):
    """The material and joint stages trace a shadow table before their first step (a minute
    or more at 128 px and above); a Ctrl-C during it stops it at the next chunk instead of
    waiting for the whole table."""
    import invrender.render.visibility as visibility
    from invrender.optim import material
    from invrender.optim.material import MaterialFitConfig, _colour_masks, run_views_and_geometry

    run, _ = blob_material_run
    cfg, vs, train, _, model = run_views_and_geometry(run, blob_capture)
    mc = MaterialFitConfig()
    pix = np.flatnonzero(_colour_masks(vs.masks[train], mc.boundary_px).reshape(-1))
    h, w = vs.resolution
    chunk = len(pix) // 4 + 1
    full = np.array(material._visibility_table(model, pix, h, w, cfg.trace, mc.visibility, True, chunk=chunk))
    assert full.size == len(pix) * mc.visibility.directions and (full < 1).any()

    class Stop:
        requested = False

    calls = []
    real = visibility.trace_visibility

    def pressed_in_the_first_chunk(*args, **kwargs):
        calls.append(1)
        Stop.requested = True
        return real(*args, **kwargs)

    monkeypatch.setattr(visibility, "trace_visibility", pressed_in_the_first_chunk)
    assert material._visibility_table(model, pix, h, w, cfg.trace, mc.visibility, True, chunk=chunk, stop=Stop) is None
    assert len(calls) == 1  # of 4 chunks


def test_stage_status_tells_complete_stopped_and_unfinished_stages_and_loaders_warn(tmp_path):
    """``stage_status`` reads how each begun stage ended from the files it writes (a metrics
    file cut short reads as unfinished); the warning names the run, the stage and the command
    that finishes it with the stage's own settings, once per run, stage and status; a
    transferred run reports the stages it was made from and sends the user there; the
    diagnosis page shows a stopped stage."""
    import warnings

    import pytest

    from invrender.diagnose.report import _stopped_stages_note
    from invrender.optim.evaluate import finish_hint, stage_status, warn_stopped_stages

    run = tmp_path / "run"
    run.mkdir()
    assert stage_status(run) == {}
    (run / "config.json").write_text("{}")
    assert stage_status(run) == {"geometry": "unfinished"}  # begun, no metrics: crashed or running
    (run / "metrics.json").write_text('{"iterations": 3, "interr')  # a write cut short
    assert stage_status(run) == {"geometry": "unfinished"}
    (run / "metrics.json").write_text(json.dumps({"interrupted": False}))
    (run / "material_config.json").write_text(json.dumps({"iters": 500, "specular_model": "split_sum"}))
    (run / "material_metrics.json").write_text(json.dumps({"interrupted": True}))
    (run / "joint_log.jsonl").write_text("")
    assert stage_status(run) == {"geometry": "complete", "material": "interrupted", "joint": "unfinished"}
    with pytest.warns(UserWarning) as caught:
        assert warn_stopped_stages(run, ("geometry", "material", "joint")) == stage_status(run)
    msgs = [str(w.message) for w in caught]
    assert len(msgs) == 2 and all(str(run) in m for m in msgs)
    assert "material stage was stopped by Ctrl-C" in msgs[0]
    assert f"--out {run} --stage material --iters 500 --specular-model split_sum" in msgs[0]
    assert "no joint_metrics.json" in msgs[1] and "--stage joint`" in msgs[1]
    with warnings.catch_warnings():  # said once per run, stage and status
        warnings.simplefilter("error")
        warn_stopped_stages(run, ("geometry", "material", "joint"))
    (run / "joint_metrics.json").write_text(json.dumps({"interrupted": True, "iterations": 120, "iters_planned": 300}))
    assert "--stage joint --iters 180`" in finish_hint(run, "joint")
    (run / "material_metrics.json").write_text(json.dumps({"iterations": 3}))  # written before the key existed
    (run / "joint_metrics.json").write_text(json.dumps({"interrupted": False}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert warn_stopped_stages(run, ("geometry", "material", "joint")) == {
            "geometry": "complete", "material": "complete", "joint": "complete"}
    # a transfer: the stages of its sources, and the hint sends the user there
    (run / "transfer.json").write_text(json.dumps({"material_run": "/runs/a", "geometry_run": "/runs/b",
                                                   "source_stages": {"geometry": "complete",
                                                                     "material": "interrupted"}}))
    assert stage_status(run) == {"geometry": "complete", "material": "interrupted"}
    with pytest.warns(UserWarning, match="transferred from, the material stage .* finish it in /runs/a, the run it "
                                         "was transferred from, and transfer again"):
        warn_stopped_stages(run, ("material",))
    note = _stopped_stages_note(stage_status(run), str(run))
    assert "material stage is interrupted" in note and "geometry" not in note and "/runs/a" in note
    (run / "transfer.json").unlink()
    (run / "material_metrics.json").write_text(json.dumps({"interrupted": True}))
    note = _stopped_stages_note(stage_status(run), str(run))
    assert "--stage material --iters 500" in note
    assert _stopped_stages_note({"geometry": "complete"}, "runs/x") == "" and _stopped_stages_note(None, None) == ""
