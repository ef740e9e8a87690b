"""The material-and-light stage: with the fitted geometry frozen, replace the neural
renderer by the SVBRDF network and an SG environment light and fit both to the photos.

``invrender fit DATASET --out RUN --stage material`` runs it on a run whose geometry stage
is done. It writes ``RUN/material_config.json``, checkpoints ``RUN/checkpoints/material-NNNNNNN.npz``,
the light as ``RUN/light_sg.npy`` (``[K, 7]``: axis, sharpness, RGB amplitude, our frame) and
``RUN/envmap.exr`` (Mitsuba's envmap convention), ``RUN/material_log.jsonl`` and
``RUN/material_metrics.json``.

Shadows (the environment's self-occlusion) come from a visibility table traced once on the
frozen geometry. Not modelled: interreflection; a surface in a cavity is explained by darker
albedo.

Ctrl-C ends either stage cleanly: the current step finishes, the stage's outputs are written
for the steps done (``"interrupted": true`` in its metrics) and ``KeyboardInterrupt`` is raised
again. Stopped before its first step, a stage leaves the run as it found it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..appearance.svbrdf import SVBRDFConfig, SVBRDFNetwork
from ..config import dataclass_from_dict, git_hash, write_json
from ..errors import InvRenderError
from ..light.sg import TrainableSGLight, initial_lobes, lobes_to_envmap
from ..nn import Adam, array3f
from ..render.visibility import VisibilityConfig
from ..variant import jit


@dataclass
class MaterialFitConfig:
    """The material-and-light stage (``RUN/material_config.json``)."""

    iters: int = 1000
    """Optimisation steps."""
    batch_rays: int = 2048
    """Rays per step, drawn from the training pixels inside the (eroded) masks."""
    lr: float = 5e-3
    """Adam learning rate of the SVBRDF network."""
    light_lr: float = 2e-2
    """Adam learning rate of the raw light parameters (axis, log sharpness, log amplitude)."""
    lr_final_factor: float = 0.1
    """Both learning rates decay exponentially to this fraction at the last step."""
    lobes: int = 128
    """Number of SG lobes of the environment light (PhySG: 128)."""
    light_overlap: float = 1.0
    """Initial lobe width in units of the mean spacing of the Fibonacci axes (1.0: sharpness
    10 for 128 lobes, a uniform grey sky within 0.5 %; wider lobes are slow to sharpen)."""
    boundary_px: int = 1
    """Pixels this close to a mask edge are not used (their colour blends in background)."""
    log_every: int = 25
    """Log (and read back the loss) every k steps."""
    checkpoint_every: int = 500
    """Write a checkpoint every k steps."""
    seed: int = 0
    """Seed of the ray sampling."""
    shadows: bool = True
    """Model the visibility of the environment (shadow rays against the SDF)."""
    specular_model: str = "sg_product"
    """How the SG shading weights the specular lobe (:data:`invrender.render.sg_shading.SPECULAR_MODELS`):
    ``sg_product``, PhySG's Fresnel and masking at each product lobe's axis (also how a
    ``material_config.json`` without the key is read), or ``split_sum``, the lobe's exact
    directional albedo times the light averaged over it. The split sum shades more
    accurately (the lobe's energy is exact, 0.1 % under a constant sky against 25 %) and
    recovers roughness better (`knot` MAE 0.126 -> 0.112, `bowl` 0.32-0.33 -> 0.24-0.26), but relit
    the `bowl` 0.6 dB worse in two fits out of two (albedo 0.6 dB worse) and the `knot` the
    same, so it is not the default (docs/benchmarks.md, "The split-sum specular")."""
    svbrdf: SVBRDFConfig = field(default_factory=SVBRDFConfig)
    """The SVBRDF network and its priors."""
    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)
    """Shadow-ray sampling (precomputed per training pixel, traced on the fly for renders)."""


def _material_model(run: Path, vs, train):
    from .evaluate import read_run_config
    from .trainer import model_from_checkpoint

    cfg = read_run_config(run)
    ckpts = sorted((run / "checkpoints").glob("ckpt-*.npz"))
    if not ckpts:
        raise InvRenderError(f"{run}/checkpoints: no geometry checkpoint; run the geometry stage first "
                             f"(`invrender fit DATASET --out {run}`)")
    return cfg, model_from_checkpoint(cfg, vs.K[train], vs.c2w[train], ckpts[-1])


def run_viewset(cfg, dataset):
    """*dataset* (a capture's path, or a loaded ``ViewSet``) resampled as the run of config
    *cfg* was fitted (its ``[data]`` images, split, factor, downscale and resolution)."""
    from ..data.resample import resample_viewset

    vs = cfg.data.load(dataset)
    return resample_viewset(vs, cfg.data.downscale if cfg.data.downscale > 1 else None, cfg.data.res or None)


def run_views_and_geometry(run: Path, dataset=None):
    """(run config, views resampled as fitted, train and held-out positions, geometry model)."""
    from .evaluate import read_run_config
    from .trainer import holdout_split

    from .evaluate import warn_stopped_stages

    from .evaluate import require_fitted_dataset

    cfg = read_run_config(run)
    warn_stopped_stages(run, ("geometry",))
    own = json.loads((run / "config.json").read_text())["dataset"]
    dataset = own if dataset is None else dataset
    vs = run_viewset(cfg, dataset)
    if isinstance(dataset, (str, Path)) and Path(dataset).resolve() == Path(own).resolve():
        # the run's own captures must load as they did when it was fitted (a loader that now
        # picks other images, masks or normalisation would misplace the geometry silently)
        require_fitted_dataset(run, vs)
    train, held = holdout_split(vs.n_views, cfg.data.holdout_every)
    cfg, model = _material_model(run, vs, train)
    return cfg, vs, train, held, model


def _colour_masks(masks: np.ndarray, boundary_px: int) -> np.ndarray:
    """The masks less a band of *boundary_px* pixels along their edges (pixels whose colour
    is the object's, not a blend with the background)."""
    from scipy import ndimage

    if boundary_px <= 0:
        return masks
    return np.stack([ndimage.binary_erosion(m, np.ones((3, 3), bool), iterations=boundary_px, border_value=1)
                     for m in masks])


def material_config_of(run: str | Path) -> "MaterialFitConfig":
    """The :class:`MaterialFitConfig` *run*'s material stage was fitted with
    (``RUN/material_config.json``)."""
    from ..render.sg_shading import SPECULAR_MODELS

    run = Path(run)
    path = run / "material_config.json"
    if not path.exists():
        raise InvRenderError(f"{run}: no material stage (no material_config.json); run "
                             f"`invrender fit DATASET --out {run} --stage material`")
    raw = json.loads(path.read_text())
    raw.pop("git", None)
    sv = dataclass_from_dict(SVBRDFConfig, raw.pop("svbrdf", {}), f"{path} [svbrdf]")
    vis = dataclass_from_dict(VisibilityConfig, raw.pop("visibility", {}), f"{path} [visibility]")
    raw.setdefault("specular_model", "sg_product")  # written before the key existed
    mc = dataclass_from_dict(MaterialFitConfig, raw, str(path))
    if mc.specular_model not in SPECULAR_MODELS:
        raise InvRenderError(f"{path}: specular_model {mc.specular_model!r} is not one of {', '.join(SPECULAR_MODELS)}")
    mc.svbrdf, mc.visibility = sv, vis
    return mc


def load_material(run: str | Path, model, warn: tuple[str, ...] = ("material", "joint")):
    """The fitted :class:`PhysicalRenderer` of *run* (latest material checkpoint). *warn*: the
    stages to warn about when they did not run to their end."""
    from ..render.physical import PhysicalRenderer

    run = Path(run)
    mc = material_config_of(run)
    ckpts = sorted((run / "checkpoints").glob("material-*.npz"))
    if not ckpts:
        raise InvRenderError(f"{run}/checkpoints: no material checkpoint")
    from .evaluate import warn_stopped_stages

    warn_stopped_stages(run, warn)
    from ..render.physical import traced_visibility

    transferred = (run / "transfer.json").exists()
    feature_dim = model.sdf.cfg.feature_dim
    if transferred:  # the SVBRDF network was fitted on the source run's geometry features
        from .trainer import RunConfig

        feature_dim = RunConfig.from_dict(json.loads((run / "source_config.json").read_text())["config"]).sdf.feature_dim
    phys = PhysicalRenderer(SVBRDFNetwork(mc.svbrdf, feature_dim), TrainableSGLight(initial_lobes(mc.lobes)),
                            mc.visibility, traced_visibility(model.sdf, mc.visibility) if mc.shadows else None,
                            specular_model=mc.specular_model)
    state = dict(np.load(ckpts[-1]))
    ns = jit()
    params = {}
    for k, v in phys.params().items():
        arr = np.asarray(state[f"param/{k}"], np.float32)
        params[k] = ns.TensorXf(arr.reshape(v.shape)) if isinstance(v, ns.TensorXf) else ns.Float(arr.ravel())
    phys.load_params(params)
    if transferred:
        phys = load_transferred_material(run, phys)
    return mc, phys


def material_stage_complete(run: str | Path) -> bool:
    """Whether *run* has a material stage that ran to its end: one stopped by Ctrl-C has
    ``"interrupted": true`` in ``material_metrics.json``, and one that crashed has none."""
    metrics = Path(run) / "material_metrics.json"
    return ((Path(run) / "material_config.json").exists() and metrics.exists()
            and not json.loads(metrics.read_text()).get("interrupted", False))


def fit_material(run: str | Path, dataset=None, mc: MaterialFitConfig | None = None, quiet: bool = False) -> dict:
    """Fit the SVBRDF and the SG light of *run* (geometry frozen). Returns the metrics.
    An earlier material stage of the run is replaced once the first step is done."""
    from ..data.image_io import linear_to_srgb
    from ..render.physical import PhysicalRenderer
    from .trainer import StopOnSigint

    run = Path(run)
    mc = mc or MaterialFitConfig()
    if mc.iters < 1:
        raise InvRenderError(f"the material stage needs at least one step, not iters = {mc.iters}: pass "
                             f"--iters N (--stage material) or --material-iters N with N >= 1")
    cfg, vs, train, _, model = run_views_and_geometry(run, dataset)

    imgs, msks = vs.images[train], vs.masks[train]
    colour = _colour_masks(msks, mc.boundary_px)
    pix_ok = np.flatnonzero(colour.reshape(-1))
    if len(pix_ok) == 0:
        raise InvRenderError(f"{vs.root}: the masks of the training views are empty")
    target_all = array3f(linear_to_srgb(imgs).reshape(-1, 3).T)
    # initial light: grey, bright enough that albedo 0.5 explains the mean in-mask radiance
    mean_rad = float(imgs.reshape(-1, 3)[pix_ok].mean())
    light = TrainableSGLight(initial_lobes(mc.lobes, radiance=max(mean_rad / 0.5, 1e-3), overlap=mc.light_overlap))
    phys = PhysicalRenderer(SVBRDFNetwork(mc.svbrdf, cfg.sdf.feature_dim), light, mc.visibility,
                            specular_model=mc.specular_model)
    with StopOnSigint() as stop:
        return _material_loop(run, mc, cfg, model, phys, light, imgs.shape[:3], pix_ok, target_all, stop, quiet)


def finetune_material(run: str | Path, out: str | Path, photos: np.ndarray, steps: int, lr_factor: float = 1 / 3,
                      dataset=None, quiet: bool = True) -> dict:
    """A copy of *run* in *out* (which must not exist) whose material and light are fitted
    again, from the run's own, for *steps* steps to *photos* (``[n_views, H, W, 3]`` linear,
    the views of *dataset* as :func:`run_views_and_geometry` loads them; the training views
    are used) at *lr_factor* times the material stage's learning rates. The geometry stays
    the run's. This is the diagnosis's brief light and material fine-tune through an
    extension: *photos* are the captures with the extension's change taken out. Returns the
    copy's material metrics; Ctrl-C stops it as it stops the material stage."""
    import dataclasses
    import shutil

    from ..data.image_io import linear_to_srgb
    from .trainer import StopOnSigint

    run, out = Path(run), Path(out)
    if out.exists():
        raise InvRenderError(f"{out} exists: the fine-tuned copy of {run} needs a new directory")
    if steps < 1:
        raise InvRenderError(f"the material fine-tune needs at least one step, not {steps}")
    cfg, vs, train, _, model = run_views_and_geometry(run, dataset)
    if photos.shape != vs.images.shape:
        raise InvRenderError(f"photos of shape {photos.shape} for the {vs.images.shape} views of {vs.root}")
    mc, phys = load_material(run, model, warn=())
    shutil.copytree(run, out, ignore=shutil.ignore_patterns("previews"))
    imgs = np.maximum(photos[list(train)], 0.0).astype(np.float32)
    pix_ok = np.flatnonzero(_colour_masks(vs.masks[list(train)], mc.boundary_px).reshape(-1))
    target = array3f(linear_to_srgb(imgs).reshape(-1, 3).T)
    mft = dataclasses.replace(mc, iters=steps, lr=mc.lr * lr_factor, light_lr=mc.light_lr * lr_factor,
                              checkpoint_every=10**9, log_every=max(steps // 4, 1), seed=mc.seed + 1)
    with StopOnSigint() as stop:
        return _material_loop(out, mft, cfg, model, phys, phys.light, imgs.shape[:3], pix_ok, target, stop, quiet)


def _material_loop(run: Path, mc: MaterialFitConfig, cfg, model, phys, light, shape, pix_ok, target_all,
                   stop, quiet: bool) -> dict:
    """:func:`fit_material`'s visibility table, optimisation and outputs. *shape*: the
    training views' ``(n_views, H, W)``; *pix_ok*: the flat indices of the pixels fitted;
    *stop*: the :class:`~invrender.optim.trainer.StopOnSigint` ending it early."""
    import drjit as dr
    from tqdm import tqdm

    from ..data.image_io import write_exr
    from ..errors import NoSurfaceHit
    from ..render.idr import render_rays, require_hits
    from .losses import mean, rgb_l1, scalar
    from .trainer import _no_surface_error, save_npz

    ns = jit()
    n_train, h, w = shape
    t_vis = time.perf_counter()
    if mc.shadows:
        table = _visibility_table(model, pix_ok, h, w, cfg.trace, mc.visibility, quiet, stop=stop)
        if table is None:  # Ctrl-C while the table was traced: before the first step, the run is as it was
            raise KeyboardInterrupt
        row_of_pixel = np.full(n_train * h * w, 0, np.int64)
        row_of_pixel[pix_ok] = np.arange(len(pix_ok))
    vis_seconds = time.perf_counter() - t_vis
    opt = Adam(phys.params(), lr=mc.lr)
    for k in opt.params:
        if k.startswith("light/"):
            opt.lr_scale[k] = mc.light_lr / mc.lr
    sv = mc.svbrdf
    log_path = run / "material_log.jsonl"
    history, t0, compile_s = [], time.perf_counter(), None

    def replace_earlier_stage():  # once a step is done: a stage stopped before that changes nothing
        for old in (run / "checkpoints").glob("material-*.npz"):
            old.unlink()
        (run / "material_metrics.json").unlink(missing_ok=True)  # written when the stage ends
        save(1)  # the run stays loadable whatever happens next
        write_json(run / "material_config.json", {**asdict(mc), "git": git_hash()}, default=list)
        log_path.write_text("")

    def save(it):
        save_npz(run / "checkpoints" / f"material-{it:07d}.npz", opt.state_numpy())

    done = 0
    bar = tqdm(total=mc.iters, desc="material", disable=quiet, dynamic_ncols=True)
    for it in range(mc.iters):
        if stop.requested:
            break
        t_it = time.perf_counter()
        rng = np.random.default_rng([mc.seed, 7, it])
        pix = pix_ok[rng.integers(0, len(pix_ok), mc.batch_rays)]
        jitter = rng.random((2, mc.batch_rays))
        v = pix // (h * w)
        rem = pix % (h * w)
        o, d = model.rig.rays(ns.UInt32(v.astype(np.uint32)), ns.Float((rem % w + jitter[0] - 0.5).astype(np.float32)),
                              ns.Float((rem // w + jitter[1] - 0.5).astype(np.float32)))
        phys.load_params(opt.params)
        if mc.shadows:
            rows = ns.UInt32(row_of_pixel[pix].astype(np.uint32))
            phys.visibility_source = _table_source(table, rows, mc.visibility.directions)
        try:
            res = require_hits(render_rays(model.sdf, phys, o, d, cfg.trace))
        except NoSurfaceHit as e:
            raise _no_surface_error(e, it, opt, run, "material") from None
        target = dr.gather(ns.Array3f, target_all, dr.gather(ns.UInt32, ns.UInt32(pix.astype(np.uint32)), res.hit_index))
        n_hit = dr.width(res.hit_index)
        l_rgb = rgb_l1(res.rgb_hit, target, dr.full(ns.Float, 1.0, n_hit), mc.batch_rays)
        loss = l_rgb
        # priors: smoothness (parameters at x vs a nearby point) and sparse metal
        x = dr.detach(res.x_hit)
        with dr.suspend_grad():
            rng_n = rng.normal(size=(3, n_hit)).astype(np.float32) * sv.smoothness_sigma
            x2 = x + array3f(rng_n)
            f1 = model.sdf(x, with_gradient=False, with_feature=True).feature
            f2 = model.sdf(x2, with_gradient=False, with_feature=True).feature
        p1, p2 = phys.svbrdf(x, f1), phys.svbrdf(x2, f2)
        diff = dr.abs(p1.base_color - p2.base_color)
        l_smooth = mean(diff[0] + diff[1] + diff[2] + dr.abs(p1.roughness - p2.roughness)
                        + dr.abs(p1.metallic - p2.metallic))
        l_metal = mean(p1.metallic)
        loss = loss + sv.smoothness_weight * l_smooth + sv.metallic_sparsity_weight * l_metal
        dr.backward(loss)
        opt.step(mc.lr * mc.lr_final_factor ** (it / max(1, mc.iters - 1)))
        done = it + 1
        if compile_s is None:
            compile_s = time.perf_counter() - t_it
            replace_earlier_stage()
        if (it + 1) % mc.log_every == 0 or it + 1 == mc.iters:
            mse = scalar(mean(dr.squared_norm(dr.detach(res.rgb_hit) - target))) / 3.0
            rec = {"iter": it + 1, "loss": scalar(loss), "rgb": scalar(l_rgb), "smooth": scalar(l_smooth),
                   "metallic_mean": scalar(l_metal), "psnr_batch": 10 * math.log10(1.0 / max(mse, 1e-12)),
                   "elapsed_s": time.perf_counter() - t0}
            history.append(rec)
            with open(log_path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            bar.set_postfix(loss=f"{rec['loss']:.4f}", psnr=f"{rec['psnr_batch']:.2f}")
        bar.update(1)
        if (it + 1) % mc.checkpoint_every == 0:
            save(it + 1)
    bar.close()
    if done == 0:
        raise KeyboardInterrupt  # stopped before the first step: the run is as it was
    save(done)
    if done > 1 and mc.checkpoint_every != 1:  # the first step's checkpoint was a stand-in
        (run / "checkpoints" / "material-0000001.npz").unlink(missing_ok=True)
    phys.load_params(opt.params)
    lobes = light.lobes()
    np.save(run / "light_sg.npy", lobes.to_array())
    write_exr(run / "envmap.exr", lobes_to_envmap(lobes, 256, 512))
    metrics = {"iterations": done, "fit_seconds": time.perf_counter() - t0, "first_step_seconds": compile_s,
               "visibility_seconds": vis_seconds, "interrupted": stop.requested and done < mc.iters,
               "history": history}
    write_json(run / "material_metrics.json", metrics)
    if stop.requested:
        raise KeyboardInterrupt
    return metrics


def _table_source(table, rows, m: int):
    """``visibility_source`` reading the precomputed samples of the batch's pixels (*rows*:
    the table row of each ray of the batch)."""
    import drjit as dr

    ns = jit()

    def source(x, normal, hit_index):
        n_hit = dr.width(hit_index)
        elem = dr.arange(ns.UInt32, n_hit * m)
        ray = dr.gather(ns.UInt32, hit_index, elem // m)
        return dr.gather(ns.Float, table, dr.gather(ns.UInt32, rows, ray) * m + elem % m)

    return source


def _visibility_table(model, pix, h: int, w: int, trace_cfg, vis_cfg, quiet: bool, chunk: int = 1 << 14,
                      stop=None):
    """Visibility samples ``Float [len(pix) * M]`` at the pixel-centre surface points of the
    training pixels *pix* (flat indices into ``[n_train, h, w]``); pixels whose centre ray
    misses see everything. None when *stop* (a :class:`~invrender.optim.trainer.StopOnSigint`)
    is requested between two chunks: a Ctrl-C does not wait for the whole table."""
    import drjit as dr
    from tqdm import tqdm

    from ..render.idr import render_rays
    from ..render.visibility import trace_visibility

    ns = jit()
    m = vis_cfg.directions
    out = np.ones((len(pix), m), np.float32)

    def normals(x, normal, view_dir, feature):
        return normal

    with dr.suspend_grad(), tqdm(range(0, len(pix), chunk), desc="visibility", disable=quiet,
                                 dynamic_ncols=True) as chunks:
        for s in chunks:
            if stop is not None and stop.requested:
                return None
            p = pix[s:s + chunk]
            v, rem = p // (h * w), p % (h * w)
            o, d = model.rig.rays(ns.UInt32(v.astype(np.uint32)), ns.Float((rem % w).astype(np.float32)),
                                  ns.Float((rem // w).astype(np.float32)))
            res = render_rays(model.sdf, normals, o, d, trace_cfg)
            if dr.width(res.hit_index) == 0:
                continue
            samples = np.array(trace_visibility(model.sdf, res.x_hit, res.rgb_hit, vis_cfg)).reshape(-1, m)
            out[s + np.array(res.hit_index, np.int64)] = samples
    return ns.Float(out.reshape(-1))


def evaluate_material(run: str | Path, dataset=None, spp: int = 4, edge_spp: int = 64) -> dict:
    """Held-out views of a run's material stage: image PSNR of the physical renders, and,
    where the dataset has ground truth (``gt/albedo``, ``gt/roughness``, ``gt/metallic``),
    albedo PSNR after per-channel scale alignment, roughness and metallic MAE. Writes and
    returns ``RUN/material_eval.json``. Silhouette pixels are rendered again with
    *edge_spp* rays (0: off), as in :func:`invrender.optim.evaluate.evaluate`."""
    import drjit as dr

    from ..data.image_io import linear_to_srgb, read_exr
    from ..camera.pinhole import CameraRig
    from ..metrics import channel_scale, psnr
    from ..render.idr import render_rays, scatter_hits
    from .evaluate import require_fitted_dataset

    ns = jit()
    run = Path(run)
    cfg, vs, train, held, model = run_views_and_geometry(run, dataset)
    require_fitted_dataset(run, vs)
    _, phys = load_material(run, model)
    model.renderer = phys
    h, w = vs.resolution
    gt = vs.gt_dir
    has_gt = gt is not None and (gt / "albedo").is_dir() and cfg.data.downscale <= 1 and not cfg.data.res
    per_view, alb_p, alb_t, rough_p, rough_t, met_p, met_t = [], [], [], [], [], [], []
    for pos in held:
        r = model.render_camera(vs.K[pos], vs.c2w[pos], h, w, spp=spp, edge_spp=edge_spp)
        photo = linear_to_srgb(vs.images[pos])
        m = vs.masks[pos]
        rec = {"view": vs.view_ids[pos], "psnr": psnr(np.clip(r["rgb_srgb"], 0, 1), photo),
               "psnr_masked": psnr(np.clip(r["rgb_srgb"], 0, 1), photo, m)}
        per_view.append(rec)
        if not has_gt:
            continue
        # BRDF parameters at the pixel centres
        captured = {}

        def recorder(x, normal, view_dir, feature):
            captured["p"] = phys.svbrdf(x, feature)
            return captured["p"].base_color

        pix = np.arange(h * w)
        with dr.suspend_grad():
            o, d = CameraRig(vs.K[pos][None], vs.c2w[pos][None]).rays(
                dr.zeros(ns.UInt32, h * w), ns.Float((pix % w).astype(np.float32)), ns.Float((pix // w).astype(np.float32)))
            out = render_rays(model.sdf, recorder, o, d, cfg.trace)
            if "p" not in captured:  # the view shows no surface: no BRDF parameters to compare
                continue
            p = captured["p"]
            alb = np.array(scatter_hits(p.base_color, out.hit_index, h * w)).T
            rough = np.array(scatter_hits(ns.Array3f(p.roughness), out.hit_index, h * w))[0]
            met = np.array(scatter_hits(ns.Array3f(p.metallic), out.hit_index, h * w))[0]
        sel = (m & np.array(out.hit, bool).reshape(h, w)).reshape(-1)
        name = f"{vs.view_name(pos)}.exr"
        alb_p.append(alb[sel]); alb_t.append(read_exr(gt / "albedo" / name).reshape(-1, 3)[sel])
        if (gt / "roughness").is_dir():
            rough_p.append(rough[sel]); rough_t.append(read_exr(gt / "roughness" / name).reshape(-1, 3)[sel, 0])
        if (gt / "metallic").is_dir():
            met_p.append(met[sel]); met_t.append(read_exr(gt / "metallic" / name).reshape(-1, 3)[sel, 0])
    result = {"run": str(run), "heldout_views": [vs.view_ids[i] for i in held], "spp": spp, "edge_spp": edge_spp,
              "psnr": float(np.mean([p["psnr"] for p in per_view])) if per_view else None,
              "psnr_masked": float(np.mean([p["psnr_masked"] for p in per_view])) if per_view else None,
              "per_view": per_view}
    if alb_p:
        ap, at = np.concatenate(alb_p), np.concatenate(alb_t)
        s = channel_scale(ap, at)
        result["albedo_scale"] = s.tolist()
        result["albedo_psnr_aligned"] = psnr(np.clip(ap * s, 0, 1), at)
        result["albedo_psnr_raw"] = psnr(np.clip(ap, 0, 1), at)
        # scale-free agreement of the pattern: mean per-channel Pearson correlation, over the
        # channels the true albedo varies in (a uniform albedo has no pattern: None)
        varied = [c for c in range(3) if at[:, c].std() > 1e-6 * max(abs(at[:, c]).mean(), 1e-12)]
        result["albedo_correlation"] = (float(np.mean([np.corrcoef(ap[:, c], at[:, c])[0, 1] for c in varied]))
                                        if varied and ap.std(0)[varied].min() > 0 else None)
        if rough_p:
            result["roughness_mae"] = float(np.mean(np.abs(np.concatenate(rough_p) - np.concatenate(rough_t))))
        if met_p:
            result["metallic_mae"] = float(np.mean(np.abs(np.concatenate(met_p) - np.concatenate(met_t))))
    write_json(run / "material_eval.json", result)
    return result


def load_transferred_material(run: Path, phys):
    """Turn the :class:`PhysicalRenderer` built for RUN_C (A's SVBRDF weights already loaded)
    into the transferred one: A's geometry for the lookup, the chosen light."""
    from ..light.sg import SGLobes
    from ..render.physical import TransferredSVBRDF
    from .trainer import RunConfig, model_from_checkpoint

    src_cfg = RunConfig.from_dict(json.loads((run / "source_config.json").read_text())["config"],
                                  where=str(run / "source_config.json"))
    eye = np.eye(3)[None]
    cam = np.eye(4)[None]
    cam[0, 2, 3] = -3.0
    model_a = model_from_checkpoint(src_cfg, eye, cam, run / "checkpoints" / "source-geometry.npz")
    if model_a.sdf.cfg.feature_dim != phys.svbrdf.feature_dim and phys.svbrdf.cfg.use_feature:
        raise InvRenderError(f"{run}: the source geometry's feature size does not match its SVBRDF network")
    phys.svbrdf = TransferredSVBRDF(model_a.sdf, phys.svbrdf)
    phys.light = TrainableSGLight(SGLobes.from_array(np.load(run / "light_sg.npy"), str(run / "light_sg.npy")))
    return phys


@dataclass
class JointFitConfig:
    """The optional last stage: geometry, material and light fine-tuned together."""

    iters: int = 300
    """Optimisation steps."""
    batch_rays: int = 2048
    """Rays per step, drawn from every training pixel (the mask loss needs the outside too)."""
    sdf_lr: float = 2e-4
    """Adam learning rate of the SDF network (small: the geometry is already fitted)."""
    material_lr: float = 1e-3
    """Adam learning rate of the SVBRDF network."""
    light_lr: float = 5e-3
    """Adam learning rate of the raw light parameters."""
    seed: int = 0
    """Seed of the ray and eikonal sampling."""
    log_every: int = 25
    """Log every k steps."""


def fit_joint(run: str | Path, dataset=None, jc: JointFitConfig | None = None, quiet: bool = False) -> dict:
    """Fine-tune the SDF, the SVBRDF and the light of *run* together with the photometric
    loss of the physical model plus IDR's mask and eikonal losses (at the geometry stage's
    final mask sharpness). Shadows use the material stage's visibility table, recomputed once
    here for the current geometry and then held fixed. Writes a new geometry checkpoint
    ``ckpt-*.npz`` and material checkpoint ``material-*.npz`` (the loaders take the newest),
    ``mesh.ply`` and ``joint_log.jsonl`` / ``joint_metrics.json``."""
    from .trainer import StopOnSigint

    jc = jc or JointFitConfig()
    if jc.iters < 1:
        raise InvRenderError(f"the joint fine-tune needs at least one step, not iters = {jc.iters}: pass "
                             f"--iters N (--stage joint) or --joint-iters N with N >= 1")
    with StopOnSigint() as stop:
        return _fit_joint(Path(run), dataset, jc, stop, quiet)


def _fit_joint(run: Path, dataset, jc: JointFitConfig, stop, quiet: bool) -> dict:
    """:func:`fit_joint` with *stop*, the :class:`~invrender.optim.trainer.StopOnSigint` ending it early."""
    import drjit as dr
    from tqdm import tqdm

    from ..data.image_io import linear_to_srgb, write_exr
    from ..errors import NoSurfaceHit
    from ..render.idr import render_rays, require_hits
    from .losses import rgb_l1, scalar
    from .trainer import _no_surface_error, export_mesh, geometry_losses, save_npz

    ns = jit()
    cfg, vs, train, _, model = run_views_and_geometry(run, dataset)
    if (run / "transfer.json").exists():
        raise InvRenderError(f"{run}: a transferred run has no photos of its material to fine-tune on")
    mc, phys = load_material(run, model, warn=("material",))  # this stage is the joint one
    geo_it = int(np.load(sorted((run / "checkpoints").glob("ckpt-*.npz"))[-1])["iteration"])
    mat_it = int(sorted((run / "checkpoints").glob("material-*.npz"))[-1].stem.split("-")[1])
    imgs, msks = vs.images[train], vs.masks[train]
    n_train, h, w = imgs.shape[:3]
    colour = _colour_masks(msks, mc.boundary_px)
    target_all = array3f(linear_to_srgb(imgs).reshape(-1, 3).T)
    mask_all = ns.Bool(msks.reshape(-1))
    colour_all = ns.Bool(colour.reshape(-1))
    phys.visibility_source = None
    if mc.shadows:
        pix_ok = np.flatnonzero(colour.reshape(-1))
        table = _visibility_table(model, pix_ok, h, w, cfg.trace, mc.visibility, quiet, stop=stop)
        if table is None:  # Ctrl-C while the table was traced: before the first step, the run is as it was
            raise KeyboardInterrupt
        row_of_pixel = np.zeros(n_train * h * w, np.int64)
        row_of_pixel[pix_ok] = np.arange(len(pix_ok))
    geo_params = {k: v for k, v in model.params().items() if k.startswith("sdf/")}
    params = {**geo_params, **phys.params()}
    opt = Adam(params, lr=jc.material_lr)
    for k in opt.params:
        opt.lr_scale[k] = (jc.sdf_lr if k.startswith("sdf/") else jc.light_lr if k.startswith("light/")
                           else jc.material_lr) / jc.material_lr
    fc = cfg.fit
    alpha = fc.mask_alpha * 2.0 ** fc.mask_alpha_doublings
    log_path = run / "joint_log.jsonl"
    history, t0, done = [], time.perf_counter(), 0
    bar = tqdm(total=jc.iters, desc="joint", disable=quiet, dynamic_ncols=True)
    for it in range(jc.iters):
        if stop.requested:
            break
        rng = np.random.default_rng([jc.seed, 11, it])
        pix = rng.integers(0, n_train * h * w, jc.batch_rays)
        jitter = rng.random((2, jc.batch_rays))
        v, rem = pix // (h * w), pix % (h * w)
        model.load_params({**model.params(), **{k: opt.params[k] for k in geo_params}})
        phys.load_params({k: opt.params[k] for k in opt.params if not k.startswith("sdf/")})
        if mc.shadows:
            phys.visibility_source = _table_source(table, ns.UInt32(row_of_pixel[pix].astype(np.uint32)),
                                                   mc.visibility.directions)
        o, d = model.rig.rays(ns.UInt32(v.astype(np.uint32)), ns.Float((rem % w + jitter[0] - 0.5).astype(np.float32)),
                              ns.Float((rem // w + jitter[1] - 0.5).astype(np.float32)))
        try:
            res = require_hits(render_rays(model.sdf, phys, o, d, cfg.trace, with_min_sdf=True))  # mask loss
        except NoSurfaceHit as e:
            raise _no_surface_error(e, it, opt, run, "joint") from None
        pix_d = ns.UInt32(pix.astype(np.uint32))
        gt_mask = dr.gather(ns.Bool, mask_all, pix_d)
        hit_pix = dr.gather(ns.UInt32, pix_d, res.hit_index)
        w_hit = dr.select(dr.gather(ns.Bool, colour_all, hit_pix), 1.0, 0.0)
        l_rgb = rgb_l1(res.rgb_hit, dr.gather(ns.Array3f, target_all, hit_pix), w_hit, jc.batch_rays)
        l_mask, l_eik = geometry_losses(model.sdf, res, gt_mask, alpha, jc.batch_rays, fc.eikonal_points, rng, o, d,
                                        fc.mask_hit_point, cfg.trace)
        loss = fc.rgb_weight * l_rgb + fc.mask_weight * l_mask + fc.eikonal_weight * l_eik
        dr.backward(loss)
        opt.step()
        if done == 0:  # the run changes once a step is done
            log_path.write_text("")
            (run / "joint_metrics.json").unlink(missing_ok=True)  # written when the stage ends
        done = it + 1
        if (it + 1) % jc.log_every == 0 or it + 1 == jc.iters:
            rec = {"iter": it + 1, "loss": scalar(loss), "rgb": scalar(l_rgb), "mask": scalar(l_mask),
                   "eikonal": scalar(l_eik), "elapsed_s": time.perf_counter() - t0}
            history.append(rec)
            with open(log_path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            bar.set_postfix(loss=f"{rec['loss']:.4f}", rgb=f"{rec['rgb']:.4f}")
        bar.update(1)
    bar.close()
    if done == 0:
        raise KeyboardInterrupt  # stopped before the first step: the run is as it was
    model.load_params({**model.params(), **{k: opt.params[k] for k in geo_params}})
    phys.load_params({k: opt.params[k] for k in opt.params if not k.startswith("sdf/")})
    # checkpoints in the formats the geometry and material loaders read
    state = opt.state_numpy()
    geo_state = {"iteration": np.array(geo_it + done), "adam.t": state["adam.t"]}
    for k, val in model.params().items():
        arr = np.array(val, np.float32)
        geo_state[f"param/{k}"] = arr
        geo_state[f"adam.m/{k}"] = state.get(f"adam.m/{k}", np.zeros_like(arr))
        geo_state[f"adam.v/{k}"] = state.get(f"adam.v/{k}", np.zeros_like(arr))
    save_npz(run / "checkpoints" / f"ckpt-{geo_it + done:07d}.npz", geo_state)
    mat_state = {key: val for key, val in state.items() if not key.split("/", 1)[-1].startswith("sdf/")}
    save_npz(run / "checkpoints" / f"material-{mat_it + done:07d}.npz", mat_state)
    lobes = phys.light.lobes()
    np.save(run / "light_sg.npy", lobes.to_array())
    write_exr(run / "envmap.exr", lobes_to_envmap(lobes, 256, 512))
    export_mesh(model, vs, run / "mesh.ply", fc.mesh_resolution)
    metrics = {"iterations": done, "iters_planned": jc.iters, "fit_seconds": time.perf_counter() - t0,
               "interrupted": stop.requested and done < jc.iters, "history": history}
    write_json(run / "joint_metrics.json", metrics)
    if stop.requested:
        raise KeyboardInterrupt
    return metrics
