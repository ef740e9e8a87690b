"""``invrender`` command line: parse, call the library, print. No logic lives here."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path
from typing import List, Optional

import typer

from .errors import InvRenderError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Physically based inverse rendering on Mitsuba 3 / Dr.Jit.")
_STATE: dict = {"variant": None}


@app.callback()
def _main(variant: Optional[str] = typer.Option(
        None, "--variant", help="Mitsuba variant (default: cuda_ad_rgb with a CUDA device, else llvm_ad_rgb)")):
    _STATE["variant"] = variant


def _use_variant():
    from .variant import set_variant

    return set_variant(_STATE["variant"])


@app.command()
def doctor(as_json: bool = typer.Option(False, "--json", help="print the report as JSON")):
    """Print Mitsuba/Dr.Jit versions, variant, libLLVM, threads; render a 32x32 self-check."""
    from .doctor import doctor as run_doctor

    r = run_doctor(_STATE["variant"])
    if as_json:
        print(json.dumps(r.to_dict(), indent=1))
    else:
        print(f"python    {r.python}")
        print(f"mitsuba   {r.mitsuba}")
        print(f"drjit     {r.drjit}")
        print(f"variant   {r.variant}")
        print(f"libLLVM   {r.llvm_path or 'none'} (version {r.llvm_version}, from {r.llvm_source})")
        print(f"cuda      {'yes' if r.cuda else 'no'}")
        print(f"threads   {r.threads}")
        status = "ok" if r.render_ok else "FAILED"
        print(f"render    32x32 white furnace: mean {r.render_mean:.4f} (expected {r.render_expected}) "
              f"in {r.render_seconds:.2f} s: {status}")
    if not r.render_ok:
        raise typer.Exit(1)


@app.command()
def synth(
    scene: Path = typer.Argument(..., help="scene description, e.g. scenes/knot.toml"),
    out: Path = typer.Option(..., "--out", help="output directory (IDR/DTU layout + gt/)"),
    views: Optional[int] = typer.Option(None, "--views", help="number of views (default: the scene's)"),
    res: Optional[int] = typer.Option(None, "--res", help="image width = height in pixels"),
    spp: Optional[int] = typer.Option(None, "--spp", help="samples per pixel"),
    effect: List[str] = typer.Option([], "--effect", help="NAME or NAME=STRENGTH; repeatable (list: invrender effects)"),
    seed: Optional[int] = typer.Option(None, "--seed", help="random seed (default: the scene's)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a non-empty --out"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
):
    """Render a multi-view synthetic capture with ground truth and optional effects."""
    from .synthetic.capture import synth as run_synth

    _use_variant()
    r = run_synth(scene, out, views=views, res=res, spp=spp, effects=effect, seed=seed,
                  overwrite=overwrite, quiet=quiet)
    effects = ", ".join(f"{k}={v:g}" for k, v in r.effects.items()) or "none"
    print(f"wrote {r.n_views} views at {r.resolution}x{r.resolution} to {r.out_dir} "
          f"(effects: {effects}) in {r.seconds:.1f} s")


@app.command("effects")
def list_effects():
    """List the synthetic effects, their default strengths and what a strength means."""
    from .synthetic.effects import EFFECTS

    for e in EFFECTS.values():
        print(f"{e.name:16s} {e.kind:6s} default {e.default_strength:<5g} {e.meaning}")


@app.command()
def inspect(
    dataset: Path = typer.Argument(..., help="dataset directory (IDR/DTU, NeRF-synthetic or LLFF)"),
    images: str = typer.Option("auto", "--images", help="auto | ldr | hdr"),
    split: str = typer.Option("train", "--split", help="NeRF-synthetic: train | val | test | all"),
    factor: Optional[int] = typer.Option(None, "--factor", min=1,
                                         help="LLFF: read images_<factor>/ (1: images/; default: the smallest "
                                              "factor with masks)"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
):
    """Load and validate a dataset and print a summary; exit 0 only when it is usable."""
    from .data import format_summary, load_dataset, summarize

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the summary lists the loader's warnings
        vs = load_dataset(dataset, images=images, split=split, factor=factor)
    summary = summarize(vs)
    print(json.dumps(summary, indent=1, default=str) if as_json else format_summary(summary))
    if not summary["usable"]:
        raise typer.Exit(1)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"invrender: warning: {message}", file=sys.stderr)


@app.command()
def fit(
    dataset: Optional[Path] = typer.Argument(None, help="dataset directory (omit with --resume to reuse the run's)"),
    out: Path = typer.Option(..., "--out", help="run directory"),
    preset: Optional[str] = typer.Option(None, "--preset", help="fast (the default) | quality | idr | tiny"),
    iters: Optional[int] = typer.Option(None, "--iters", min=1, help="optimisation steps (default: the preset's)"),
    minutes: Optional[float] = typer.Option(None, "--minutes", help="stop after this wall time, compile included"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out from its last checkpoint"),
    downscale: Optional[int] = typer.Option(None, "--downscale", min=1,
                                            help="integer downscale of images, masks, intrinsics"),
    res: Optional[int] = typer.Option(None, "--res", min=8, help="resample images to this width instead"),
    split: Optional[str] = typer.Option(None, "--split", help="NeRF-synthetic: the views of transforms_<split>.json, "
                                        "train (the default) | val | test | all"),
    factor: Optional[int] = typer.Option(None, "--factor", min=1,
                                         help="LLFF: fit images_<factor>/ (1: images/; default: the smallest factor "
                                              "with masks); recorded in the run"),
    train_cameras: bool = typer.Option(False, "--train-cameras", help="refine per-view poses (IDR's --train_cameras)"),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, help="batch seed"),
    deterministic: bool = typer.Option(False, "--deterministic",
                                       help="one Dr.Jit thread: bit-for-bit reproducible runs and resumes (slower)"),
    stage: str = typer.Option("all", "--stage",
                              help="all (geometry, material and light, then the joint fine-tune when "
                                   "--joint-iters > 0) | geometry | material | joint (material and joint run on "
                                   "the run in --out)"),
    material_iters: int = typer.Option(1000, "--material-iters", min=0,
                                       help="steps of the material-and-light stage (0: none)"),
    specular_model: str = typer.Option("sg_product", "--specular-model",
                                       help="SG shading of the specular lobe: sg_product (PhySG's) | split_sum "
                                            "(the lobe's exact energy)"),
    joint_iters: int = typer.Option(0, "--joint-iters", min=0,
                                    help="steps of the optional joint fine-tune of geometry, material and light"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
):
    """Fit a neural SDF (with IDR's neural renderer), then an SVBRDF and an SG environment
    light on the frozen geometry; writes mesh.ply, light_sg.npy, envmap.exr and metrics."""
    from .optim.material import JointFitConfig, MaterialFitConfig, fit_joint, fit_material
    from .optim.trainer import apply_overrides, fit as run_fit
    from .presets import preset as get_preset

    _use_variant()
    from .render.sg_shading import SPECULAR_MODELS

    if stage not in ("all", "geometry", "material", "joint"):
        raise InvRenderError(f"--stage {stage}: use all, geometry, material or joint")
    if specular_model not in SPECULAR_MODELS:
        raise InvRenderError(f"--specular-model {specular_model}: use {' or '.join(SPECULAR_MODELS)}")
    if minutes is not None and not minutes > 0:
        raise InvRenderError(f"--minutes {minutes}: give a positive wall time")
    if stage in ("material", "joint") and (split is not None or factor is not None):
        raise InvRenderError(f"--stage {stage} reads the views {out}/config.json names; drop --split and --factor "
                             f"(they choose the views of a new run)")
    if stage == "material":
        m = fit_material(out, dataset, MaterialFitConfig(iters=iters if iters is not None else material_iters,
                                                         specular_model=specular_model),
                         quiet=quiet)
        print(f"fitted material and light: {m['iterations']} steps in {m['fit_seconds']:.0f} s; light: {out}/envmap.exr")
        return
    if stage == "joint":
        steps = iters if iters is not None else (joint_iters or JointFitConfig.iters)
        m = fit_joint(out, dataset, JointFitConfig(iters=steps), quiet=quiet)
        print(f"fine-tuned geometry, material and light: {m['iterations']} steps in {m['fit_seconds']:.0f} s")
        return
    fixed = [flag for flag, v in (("--preset", preset), ("--downscale", downscale), ("--res", res), ("--seed", seed),
                                  ("--split", split), ("--factor", factor))
             if v is not None]
    if resume and fixed:
        raise InvRenderError(f"--resume goes on with {out}/config.json: {', '.join(fixed)} cannot change a run "
                             f"midway; drop {'it' if len(fixed) == 1 else 'them'}, or start a new run in another --out")
    cfg = None if resume else apply_overrides(get_preset(preset or "fast"), iters=iters, minutes=minutes,
                                               downscale=downscale, res=res, train_cameras=train_cameras, seed=seed,
                                               deterministic=deterministic, factor=factor, split=split)
    if not resume and dataset is None:
        raise InvRenderError("give the DATASET to fit (only --resume can omit it)")
    m = run_fit(dataset, out, cfg, resume=resume, quiet=quiet,
                stop_after_minutes=minutes if resume else None, iters_override=iters if resume else None,
                train_cameras=train_cameras, deterministic=deterministic)
    print(f"fitted {m['iterations']} steps in {m['fit_seconds']:.0f} s; mesh: {m['mesh']}")
    if stage == "all" and material_iters > 0:
        mm = fit_material(out, dataset, MaterialFitConfig(iters=material_iters, specular_model=specular_model),
                          quiet=quiet)
        print(f"fitted material and light: {mm['iterations']} steps in {mm['fit_seconds']:.0f} s; light: {out}/envmap.exr")
        if joint_iters > 0:
            mj = fit_joint(out, dataset, JointFitConfig(iters=joint_iters), quiet=quiet)
            print(f"fine-tuned geometry, material and light: {mj['iterations']} steps in {mj['fit_seconds']:.0f} s")


@app.command("eval")
def eval_cmd(
    run: Path = typer.Argument(..., help="run directory of `invrender fit`"),
    dataset: Path = typer.Argument(..., help="the dataset (with gt/ for geometry metrics)"),
    spp: int = typer.Option(4, "--spp", help="rays per pixel of the held-out renders: 1, 4, 9 or 16 (stratified)"),
    edge_spp: int = typer.Option(64, "--edge-spp", help="rays per pixel again on silhouette pixels (where the --spp "
                                 "rays disagree on the hit), a square; 0: off"),
    as_json: bool = typer.Option(False, "--json", help="print the full result as JSON"),
):
    """Chamfer-L1 against gt/mesh.ply, and PSNR/SSIM/IoU/normal error on held-out views;
    with a material stage also its held-out PSNR, scale-aligned albedo PSNR and roughness MAE."""
    from .optim.evaluate import evaluate
    from .optim.material import evaluate_material

    _use_variant()
    r = evaluate(run, dataset, spp=spp, edge_spp=edge_spp)
    mat = evaluate_material(run, dataset, spp=spp, edge_spp=edge_spp) if (Path(run) / "material_config.json").exists() else None
    if as_json:
        print(json.dumps({**r, "material": mat} if mat else r, indent=1))
        return
    for key, label in [("chamfer_l1_radius", "Chamfer-L1 (bounding radius)"), ("chamfer_l1_world", "Chamfer-L1 (scene units)"),
                       ("psnr", "held-out PSNR (dB)"), ("psnr_masked", "held-out PSNR in mask (dB)"),
                       ("ssim", "held-out SSIM"), ("mask_iou", "held-out mask IoU"),
                       ("outline_offset_px", "held-out outline offset (px)"),
                       ("normal_error_deg", "normal error (deg)")]:
        if key in r:
            print(f"{label:32s} {r[key]:.4f}")
    print(f"wrote {Path(run) / 'eval.json'}")
    if mat:
        for key, label in [("psnr", "material: held-out PSNR (dB)"), ("psnr_masked", "material: PSNR in mask (dB)"),
                           ("albedo_psnr_aligned", "albedo PSNR, scale-aligned (dB)"),
                           ("roughness_mae", "roughness MAE"), ("metallic_mae", "metallic MAE")]:
            if mat.get(key) is not None:
                print(f"{label:32s} {mat[key]:.4f}")
        print(f"wrote {Path(run) / 'material_eval.json'}")


@app.command("relight")
def relight_cmd(
    run: Path = typer.Argument(..., help="run directory with a material stage"),
    envmap: Path = typer.Option(..., "--envmap", help="equirectangular HDR environment (EXR or Radiance .hdr, Mitsuba's convention)"),
    out: Path = typer.Option(..., "--out", help="output directory: NNNN.exr (with AOVs) and NNNN.png per view"),
    rotate: float = typer.Option(0.0, "--rotate", help="turn the environment about the up axis (degrees)"),
    up: str = typer.Option("auto", "--up", help="the world direction the map's top points to: auto (the cameras' "
                           "mean up, snapped to an axis within 15 deg), +y, -y, +x, -x, +z or -z"),
    spp: int = typer.Option(64, "--spp", help="path-tracing samples per pixel"),
    views: Optional[str] = typer.Option(None, "--views", help="comma-separated dataset view indices (default: all)"),
    cameras: Optional[Path] = typer.Option(None, "--cameras", help="dataset whose cameras to use (default: the fitted one)"),
    split: Optional[str] = typer.Option(None, "--split", help="NeRF captures: the cameras of transforms_<split>.json "
                                        "(train, val, test or all; default: the run's)"),
    max_depth: int = typer.Option(8, "--max-depth", help="path length (2: direct light only)"),
    mesh_resolution: int = typer.Option(256, "--mesh-resolution", help="marching-cubes grid of the baked mesh"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
):
    """Render the reconstructed object under a new environment with Mitsuba's path tracer."""
    from .export.relight import RelightConfig, relight

    _use_variant()
    info = relight(run, envmap, out, RelightConfig(spp=spp, max_depth=max_depth, rotate_deg=rotate, up=up,
                                                   mesh_resolution=mesh_resolution),
                   views=views, cameras=cameras, quiet=quiet, split=split)
    print(f"environment up: {info['up']['chosen']}")
    print(f"relit {len(info['views'])} views in {info['render_seconds']:.1f} s (+{info['bake_seconds']:.1f} s baking) -> {out}")


@app.command("export")
def export_cmd(
    run: Path = typer.Argument(..., help="run directory with a material stage"),
    fmt: str = typer.Option(..., "--format", help="ply | obj | glb | mitsuba"),
    out: Path = typer.Option(..., "--out", help="output file (ply, obj, glb) or directory (mitsuba)"),
    texture_size: int = typer.Option(1024, "--texture-size", help="baked texture width = height"),
    mesh_resolution: int = typer.Option(256, "--mesh-resolution", help="marching-cubes grid"),
    up: str = typer.Option("auto", "--up", help="obj, glb: the world direction written as +Y: auto (the cameras' "
                           "up), +y, -y, +x, -x, +z or -z (ply and mitsuba keep the dataset frame)"),
):
    """Export the fitted mesh with its baked material (and, for mitsuba, the fitted light)."""
    from .export.files import export

    _use_variant()
    info = export(run, fmt, out, texture_size=texture_size, mesh_resolution=mesh_resolution, up=up)
    if "up" in info:
        print(f"+Y is the world's up: {info['up']['chosen']}")
    print(f"exported {info['vertices']} vertices, {info['faces']} faces -> {', '.join(info['files'])}")


@app.command("diagnose")
def diagnose_cmd(
    run: Path = typer.Argument(..., help="run directory with a material stage"),
    dataset: Path = typer.Argument(..., help="the captures it was fitted to (or others with the same cameras frame)"),
    out: Path = typer.Option(..., "--out", help="output directory: report.json, report.html, where/, residual/"),
    effects: Optional[str] = typer.Option(None, "--effects", help="comma-separated candidate effects (default: all; "
                                          "list: interreflection, shadowing, exposure, white_balance, tone_curve, "
                                          "vignetting, defocus, noise, subsurface, anisotropy, near_light, pose_error)"),
    budget_minutes: float = typer.Option(15.0, "--budget-minutes", help="wall-clock budget; effects not reached are skipped"),
    finetune_steps: int = typer.Option(200, "--finetune-steps",
                                       help="material and light steps of the fine-tune of an exposure or subsurface verdict "
                                            "(0: off)"),
    pose_refit_steps: Optional[int] = typer.Option(None, "--pose-refit-steps",
                                                   help="geometry steps of a pose_error verdict's refit, the captures "
                                                        "fitted again with the training poses refined (default 1500; "
                                                        "0: scored on the fitted model)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bars"),
    as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
):
    """Where the photos and the fitted model differ, which unmodelled effect explains it,
    and how much of the gap modelling it closes on held-out views."""
    from .diagnose import DiagnoseConfig, diagnose

    _use_variant()
    for flag, n in (("--finetune-steps", finetune_steps), ("--pose-refit-steps", pose_refit_steps)):
        if n is not None and n < 0:
            raise InvRenderError(f"{flag} {n}: give 0 (off) or a number of steps")
    cfg = DiagnoseConfig(budget_minutes=budget_minutes, finetune_steps=finetune_steps)
    if pose_refit_steps is not None:
        cfg.pose_refit_steps = pose_refit_steps
    if effects:
        cfg.effects = tuple(e.strip() for e in effects.split(",") if e.strip())
    rep = diagnose(run, dataset, out, cfg, quiet=quiet)
    if as_json:
        print(json.dumps(rep, indent=1))
        return
    g, v = rep["gap"], rep["verdict"]
    print(f"gap: PSNR {g['psnr']:.2f} dB, L1 {g['l1']:.5f} (floor {g['floor_l1']:.5f})")
    if g.get("floor_status", "measured") != "measured":
        from .diagnose.where import FLOOR_STATUS

        print(f"  noise floor: {FLOOR_STATUS[g['floor_status']]}")
    top = rep["where"]["regions"][:3]
    print("where: " + ", ".join(f"{r['name']} ({100 * r['residual_share']:.0f}% of the residual on "
                                f"{100 * r['area_share']:.0f}% of the pixels)" for r in top))
    for r in rep["effects"][:4]:
        if not r.get("skipped"):
            ft = r.get("fine_tune") or {}
            print(f"  {r['name']:16s} gap closed {r['gap_closed']:+.2f}  signature {r['signature']:.3f}"
                  f"{'' if r['supported'] else ' (not supported)'}"
                  + (f"  ({'the captures fitted again with their poses refined' if 'geometry_steps' in ft else 'with the material fine-tuned'}; "
                     f"{ft['frozen']['gap_closed']:+.2f} on the fitted model)" if "frozen" in ft else ""))
    lr = (rep.get("model_limits") or {}).get("light_resolution")
    if lr:
        print(f"  model limit: a finer light ({lr['lobes']} lobes) closes {lr['gap_closed']:+.2f} of the held-out gap "
              f"on sampled pixels (a gain {lr['gain_gap_closed']:+.2f}); not an effect, never the verdict")
    lp = (rep.get("model_limits") or {}).get("light_parallax")
    if lp:
        print(f"  model limit: the light on a sphere of radius {lp['best_radius']:g} closes "
              f"{lp['beyond_distant_gap_closed']:+.2f} beyond a distant light (se {lp['beyond_distant_se']:.2f})")
    absorbed = ", absorbed by the fit: see the report's reason" if v.get("absorbed") else ""
    print(f"verdict: {v['effect']} (gap closed {v['gap_closed']:.2f}, confidence {v['confidence']:.2f}{absorbed})"
          f" -> {out / 'report.html'}")


@app.command("transfer")
def transfer_cmd(
    run_a: Path = typer.Argument(..., help="run whose material (SVBRDF) to take"),
    run_b: Path = typer.Argument(..., help="run whose geometry (and light, if it has one) to keep"),
    out: Path = typer.Option(..., "--out", help="new run directory RUN_C"),
):
    """Put A's material on B's geometry: a new run that relight/export/eval accept."""
    from .export.transfer import transfer

    info = transfer(run_a, run_b, out)
    print(f"{out}: material of {info['material_run']} on the geometry of {info['geometry_run']}, "
          f"light of {info['light_run']}")


def main(argv: list[str] | None = None) -> int:
    """Entry point: user errors become one line on stderr and exit code 2."""
    warnings.showwarning = _show_warning
    try:
        rv = app(args=argv, standalone_mode=False)
        if isinstance(rv, int):  # click returns typer.Exit's code in non-standalone mode
            if rv == 130:  # typer turns Ctrl-C (KeyboardInterrupt) into Exit(130) itself
                print("invrender: interrupted", file=sys.stderr)
            return rv
    except InvRenderError as e:
        print(f"invrender: error: {e}", file=sys.stderr)
        return 2
    except typer.Exit as e:
        return int(e.exit_code or 0)
    except KeyboardInterrupt:
        print("invrender: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # click usage errors and the like
        try:
            import click
        except ImportError:  # typer >= 0.26 vendors click as typer._click
            from typer import _click as click

        if isinstance(e, click.exceptions.ClickException):
            e.show()
            return e.exit_code
        if isinstance(e, getattr(click.exceptions, "Abort", ())):
            return 1
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())


def entry() -> None:
    """Console-script wrapper around :func:`main`."""
    sys.exit(main())
