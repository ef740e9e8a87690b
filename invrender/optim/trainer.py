"""Geometry fitting (``invrender fit``): IDR's losses on random ray batches, coarse to fine.

A run directory holds::

    config.json        the resolved run configuration (every module's config) + dataset path
    meta.json          git hash, versions, start time, held-out views
    checkpoints/ckpt-NNNNNNN.npz   parameters, Adam moments and step (every N steps, at the end, on Ctrl-C)
    mesh.ply           extracted surface in the dataset's world coordinates (scale_mat applied)
    previews/iter-NNNNNNN.png      a held-out view: photo | render | normals
    metrics.json       losses over time (this session), fit time, first-step (compile) time
    eval.json          written by ``invrender eval``
    log.jsonl          one line per logged step

Batches are drawn by a generator seeded with (seed, step) and checkpoints hold the full
optimiser state, so ``--resume`` continues from exactly the checkpointed state; with
``deterministic`` (one thread) the whole run is bit-for-bit reproducible.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..appearance.neural_renderer import NeuralRenderer, NeuralRendererConfig
from ..camera.pinhole import CameraRig
from ..config import atomic_path, dataclass_from_dict, git_hash, read_json, write_json
from ..data.image_io import linear_to_srgb
from ..errors import InvRenderError, NoSurfaceHit
from ..geometry.sdf import SDFConfig, SDFNetwork
from ..geometry.trace import TraceConfig, min_sdf_along, ray_sphere
from ..render.idr import render_rays, require_hits, scatter_hits
from ..variant import jit
from ..nn import Adam, array3f, concat_flat
from .losses import eikonal_loss, mask_loss, opaque, rgb_l1, scalar


@dataclass
class DataConfig:
    """The ``[data]`` table: which views, at which resolution."""

    images: str = "auto"
    """``auto`` (linear EXR when present), ``ldr`` or ``hdr``."""
    downscale: int = 1
    """Integer downscale of images, masks and intrinsics (box filter)."""
    res: int = 0
    """Target image width instead of ``downscale`` (0: unused)."""
    holdout_every: int = 8
    """Every k-th view (positions 0, k, 2k, ...) is held out from fitting (0: none)."""
    factor: int = 0
    """LLFF captures: read ``images_<factor>/`` and ``masks_<factor>/`` (1: ``images/``). 0: the
    smallest factor with masks, else the smallest with images; a run records the factor it
    picked here, so every later command reads the same folder."""
    split: str = "train"
    """NeRF-synthetic captures: the views of ``transforms_<split>.json``: ``train``, ``val``,
    ``test``, or ``all`` (every split file, in that order). The other layouts ignore it."""

    def __post_init__(self):
        from ..data.nerf import SPLITS

        if self.split not in (*SPLITS, "all"):
            raise InvRenderError(f"[data] split = {self.split!r}: use one of {', '.join(SPLITS)} or 'all'")
        if self.factor < 0:
            raise InvRenderError(f"[data] factor = {self.factor}: use an LLFF images_<factor> folder's factor "
                                 f"(1, 2, 4, 8, ...), or 0 for the smallest one with masks")

    def load(self, dataset):
        """*dataset* (a capture's path; a loaded ``ViewSet`` is returned as it is) read with
        these images, split and factor, at the files' resolution (``downscale`` and ``res``
        are applied by :func:`invrender.data.resample.resample_viewset`)."""
        if hasattr(dataset, "images"):
            return dataset
        from ..data import load_dataset

        return load_dataset(dataset, images=self.images, split=self.split, factor=self.factor or None)


@dataclass
class FitConfig:
    """The ``[fit]`` table: optimisation schedule and loss weights."""

    iters: int = 3000
    """Optimisation steps."""
    minutes: float = 0.0
    """Stop after this wall time (0: no limit), compile time included."""
    batch_rays: int = 2048
    """Rays per step, drawn uniformly over all pixels of the training views."""
    lr: float = 5e-3
    """Adam learning rate of the networks (IDR's own setting: 1e-4; the ``idr`` preset uses 5e-4)."""
    lr_final_factor: float = 0.1
    """Learning rate decays exponentially to lr x this factor at the last step."""
    warmup: int = 100
    """Linear learning-rate warm-up steps."""
    camera_lr: float = 1e-4
    """Learning rate of the pose corrections (``train_cameras``; IDR's ``learning_rate_cam``).
    Over 3000 steps (the default preset's), 1e-4 and 1e-3 remove the same share of a
    synthetic 2 degree pose error (to 0.72 and 0.75 px from 1.98), but on the accurately
    posed real head 1e-3 moves every camera by 2.6 px and costs 3.8 dB of held-out PSNR,
    1e-4 0.6 dB (docs/benchmarks.md, "Camera refinement"). Short runs need more: 1e-4 over
    400 steps leaves 1.58 px."""
    train_cameras: bool = False
    """Refine per-view rotation and translation (IDR's --train_cameras). After every step
    the corrections' common motion (a similarity of the whole rig) is removed, so the written
    cameras keep fixing the frame and scale of the fit."""
    rgb_weight: float = 1.0
    """Weight of the L1 colour loss (on sRGB values)."""
    rgb_boundary_px: int = 1
    """Pixels within this many pixels of a mask edge are left out of the colour loss (they
    still count for the mask loss). A silhouette pixel's value blends object and background
    in proportion to its coverage, so fitting a surface colour to it teaches the renderer
    dark rims. 0: every pixel inside the mask, as IDR."""
    mask_weight: float = 100.0
    """Weight of IDR's mask loss."""
    mask_alpha: float = 50.0
    """Initial alpha of sigmoid(-alpha f) in the mask loss."""
    mask_alpha_doublings: int = 5
    """alpha doubles this many times, at steps 0.8 k / (d + 1) of the run, k = 1..d (IDR: 5)."""
    mask_hit_point: str = "deepest"
    """Where the mask loss evaluates f on a ray that hits the surface outside the mask:
    ``"deepest"`` (the minimal f along the ray beyond the hit, searched like a miss's closest
    point, so a ray that enters the surface by d is pulled out as hard as one that misses it
    by d is pulled in) or ``"surface"`` (IDR: the hit itself, where f = 0, so such a ray is
    pulled out with half the force a miss inside the mask is pulled in with, however deep
    it goes in; the fits end a quarter of a pixel too large, docs/benchmarks.md). Runs whose
    config.json predates the field read ``"surface"``, which reproduces them."""
    eikonal_weight: float = 0.1
    """Weight of the eikonal loss."""
    eikonal_points: int = 2048
    """Eikonal samples per step: half uniform in [-1, 1]^3, half near the current surface hits."""
    coarse_to_fine: tuple[float, ...] = (0.1, 0.3)
    """Step fractions at which the image resolution goes 1/4 -> 1/2 -> 1 (empty: full only)."""
    log_every: int = 25
    """Read the losses every k steps (reading forces a sync)."""
    checkpoint_every: int = 500
    """Checkpoint every k steps (and at the end, and on Ctrl-C)."""
    preview_every: int = 500
    """Write a preview of a held-out view every k steps (0: only at the end)."""
    mesh_resolution: int = 256
    """Marching-cubes grid for mesh.ply."""
    seed: int = 0
    """Seed of the batches (networks have their own seeds)."""
    deterministic: bool = False
    """Run Dr.Jit on one thread so the run is bit-for-bit reproducible (and ``--resume``
    continues exactly as an uninterrupted run). With several threads the order of atomic
    gradient accumulations varies, runs differ in the last bits, and Adam amplifies that;
    one thread costs about 2/3 of the throughput on 2 cores."""


@dataclass
class RunConfig:
    """Everything a fit is made of; written to ``config.json`` of the run directory."""

    data: DataConfig = field(default_factory=DataConfig)
    sdf: SDFConfig = field(default_factory=SDFConfig)
    renderer: NeuralRendererConfig = field(default_factory=NeuralRendererConfig)
    trace: TraceConfig = field(default_factory=TraceConfig)
    fit: FitConfig = field(default_factory=FitConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict, where: str = "config") -> "RunConfig":
        parts = {"data": DataConfig, "sdf": SDFConfig, "renderer": NeuralRendererConfig,
                 "trace": TraceConfig, "fit": FitConfig}
        unknown = sorted(set(d) - set(parts))
        if unknown:
            raise InvRenderError(f"{where}: unknown section(s) {unknown}; valid: {sorted(parts)}")
        d = {k: dict(v) for k, v in d.items()}
        # fields added later, with the value that reproduces runs written before them
        for section, key, legacy in _LEGACY_DEFAULTS:
            if section in d:
                d[section].setdefault(key, legacy)
        return RunConfig(**{k: dataclass_from_dict(cls, d.get(k, {}), f"{where} [{k}]") for k, cls in parts.items()})


_LEGACY_DEFAULTS = (("renderer", "reflection_frequencies", 0), ("fit", "mask_hit_point", "surface"))
"""(section, key, value) for config fields whose default changed the model: a run's
``config.json`` without the key was written before it and loads with *value*."""


def apply_overrides(cfg: RunConfig, *, iters=None, minutes=None, downscale=None, res=None,
                    train_cameras: bool = False, seed=None, deterministic: bool = False,
                    factor=None, split=None) -> RunConfig:
    """A copy of *cfg* with the command-line overrides applied."""
    fit_kw = {}
    if iters is not None:
        fit_kw["iters"] = int(iters)
    if minutes is not None:
        fit_kw["minutes"] = float(minutes)
    if train_cameras:
        fit_kw["train_cameras"] = True
    if seed is not None:
        fit_kw["seed"] = int(seed)
    if deterministic:
        fit_kw["deterministic"] = True
    data_kw = {}
    if downscale is not None:
        data_kw["downscale"] = int(downscale)
    if res is not None:
        data_kw["res"] = int(res)
    if factor is not None:
        data_kw["factor"] = int(factor)
    if split is not None:
        data_kw["split"] = str(split)
    return dataclasses.replace(cfg, fit=dataclasses.replace(cfg.fit, **fit_kw),
                               data=dataclasses.replace(cfg.data, **data_kw))


def _with_new_cameras(state: dict, params: dict, path: Path) -> dict:
    """The checkpoint *state* (read from *path*) with zero pose corrections and moments for
    the camera parameters among *params* it lacks: a run resumed with ``train_cameras`` that
    was fitted without. Any other parameter missing is an error."""
    for k, p in params.items():
        if f"param/{k}" in state:
            continue
        if not k.startswith("cam/"):
            raise InvRenderError(f"{path} has no parameter {k!r}: the checkpoint is not of the model that "
                                 f"{path.parent.parent}/config.json describes")
        zero = np.zeros(np.asarray(p).size, np.float32)
        state[f"param/{k}"], state[f"adam.m/{k}"], state[f"adam.v/{k}"] = zero, zero.copy(), zero.copy()
    return state


def without_sphere_prefit(cfg: RunConfig) -> RunConfig:
    """*cfg* with the SDF's sphere pre-fit off: for models whose weights come from a checkpoint."""
    return dataclasses.replace(cfg, sdf=dataclasses.replace(cfg.sdf, init_steps=0))


def holdout_split(n_views: int, every: int) -> tuple[list[int], list[int]]:
    """(train positions, held-out positions): positions 0, k, 2k, ... are held out."""
    held = [i for i in range(n_views) if every > 0 and i % every == 0]
    if len(held) == n_views:
        held = held[:1] if n_views > 1 else []
    train = [i for i in range(n_views) if i not in held]
    return train, held


class _Level:
    """One level of the coarse-to-fine pyramid of the training views, as Dr.Jit arrays."""

    def __init__(self, images: np.ndarray, masks: np.ndarray, factor: int, boundary_px: int = 0):
        from scipy import ndimage

        ns = jit()
        self.factor = factor
        self.n, self.h, self.w = images.shape[:3]
        srgb = linear_to_srgb(images)
        self.rgb = array3f(srgb.reshape(-1, 3).T)  # [n * h * w]
        self.mask = ns.Bool(masks.reshape(-1))
        # pixels whose colour is trusted: the mask, less a band along its edges
        colour = masks if boundary_px <= 0 else np.stack([
            ndimage.binary_erosion(m, structure=np.ones((3, 3), bool), iterations=boundary_px,
                                   border_value=1) for m in masks])
        self.colour_mask = ns.Bool(colour.reshape(-1))
        self.count = self.n * self.h * self.w


class Model:
    """The fitted model: SDF network, neural renderer and cameras, with their parameters."""

    def __init__(self, cfg: RunConfig, K: np.ndarray, c2w: np.ndarray):
        self.cfg = cfg
        self.sdf = SDFNetwork(cfg.sdf)
        self.renderer = NeuralRenderer(cfg.renderer, cfg.sdf.feature_dim)
        self.rig = CameraRig(K, c2w, refine=cfg.fit.train_cameras)

    def params(self) -> dict:
        return {**{f"sdf/{k}": v for k, v in self.sdf.params().items()},
                **{f"renderer/{k}": v for k, v in self.renderer.params().items()},
                **{f"cam/{k}": v for k, v in self.rig.params().items()}}

    def load_params(self, p: dict) -> None:
        def part(prefix):
            return {k[len(prefix):]: v for k, v in p.items() if k.startswith(prefix)}

        self.sdf.load_params(part("sdf/"))
        self.renderer.load_params(part("renderer/"))
        self.rig.load_params(part("cam/"))

    def render_camera(self, K: np.ndarray, c2w: np.ndarray, h: int, w: int, spp: int = 1, edge_spp: int = 0) -> dict:
        """Render a camera that is not in the rig (e.g. a held-out view): K ``[3, 3]``, c2w
        ``[4, 4]`` in normalised coordinates, no pose correction. See :meth:`render_view`."""
        return self.render_view(0, h, w, spp=spp, rig=CameraRig(K[None], c2w[None]), edge_spp=edge_spp)

    def render_view(self, view: int, h: int, w: int, chunk: int = 1 << 14, spp: int = 1, rig=None,
                    edge_spp: int = 0) -> dict:
        """Render a full view of *rig* (default: the model's; *view* indexes it): sRGB colour,
        normals, hit coverage, each ``[H, W, ...]``. ``spp`` a square: 1 (pixel centres), 4 (2 x 2), ...

        Sub-pixel samples are averaged in *linear* radiance (misses count as black), as a
        camera's pixel integrates light, and only then encoded to sRGB: averaging sRGB values
        darkens every partly covered silhouette pixel.

        ``edge_spp`` (a square larger than ``spp``; 0: off) is adaptive anti-aliasing: pixels
        whose ``spp`` samples disagree on hitting the surface, and pixels whose coverage
        differs from one of their 8 neighbours', are rendered again with ``edge_spp``
        stratified samples. Coverage from 4 samples is quantised to quarters, which is most
        of the error along silhouettes."""
        import drjit as dr
        from scipy.ndimage import maximum_filter, minimum_filter

        from ..data.image_io import linear_to_srgb, srgb_to_linear

        ns = jit()

        def grid(count: int, name: str) -> list:
            side = int(round(math.sqrt(count)))
            if side * side != count or side < 1:
                raise InvRenderError(f"{name} {count}: use a square number (1, 4, 9, 16, ...): the samples form a stratified grid")
            return [((i + 0.5) / side - 0.5, (j + 0.5) / side - 0.5) for i in range(side) for j in range(side)]

        def render_pixels(pixels: np.ndarray, offsets: list):
            """Mean linear radiance, normal and coverage of *pixels* over the sub-pixel *offsets*."""
            rgb_lin = np.zeros((len(pixels), 3), np.float32)
            nrm = np.zeros((len(pixels), 3), np.float32)
            cov = np.zeros(len(pixels), np.float32)
            with dr.suspend_grad():
                for s in range(0, len(pixels), chunk):
                    pix = pixels[s:s + chunk]
                    sl = slice(s, s + len(pix))
                    for dx, dy in offsets:
                        col = ns.Float((pix % w).astype(np.float32) + dx)
                        row = ns.Float((pix // w).astype(np.float32) + dy)
                        view_idx = dr.zeros(ns.UInt32, len(pix)) + view
                        o, d = (rig or self.rig).rays(view_idx, col, row)
                        out = render_rays(self.sdf, self.renderer, o, d, self.cfg.trace)
                        n = len(pix)
                        rgb_srgb = np.array(scatter_hits(out.rgb_hit, out.hit_index, n)).T
                        rgb_lin[sl] += srgb_to_linear(np.clip(rgb_srgb, 0.0, 1.0)) / len(offsets)
                        nrm[sl] += np.array(scatter_hits(out.normal_hit, out.hit_index, n)).T / len(offsets)
                        cov[sl] += np.array(out.hit, dtype=np.float32) / len(offsets)
            return rgb_lin, nrm, cov

        offsets = grid(spp, "spp")
        rgb_linear, normal, hits = render_pixels(np.arange(h * w), offsets)
        if edge_spp and edge_spp > spp:
            edge_offsets = grid(edge_spp, "edge_spp")
            cov = hits.reshape(h, w)
            # partly covered pixels, and both sides of any change of coverage
            edge = np.flatnonzero(((cov > 0) & (cov < 1)) | (maximum_filter(cov, 3) != minimum_filter(cov, 3)))
            if len(edge):
                rgb_linear[edge], normal[edge], hits[edge] = render_pixels(edge, edge_offsets)
        rgb = linear_to_srgb(rgb_linear).astype(np.float32)
        return {"rgb_srgb": rgb.reshape(h, w, 3), "normal": normal.reshape(h, w, 3), "hit": hits.reshape(h, w)}


def model_from_checkpoint(cfg: RunConfig, K: np.ndarray, c2w: np.ndarray, ckpt: str | Path) -> Model:
    """A :class:`Model` for cameras (K, c2w) with the parameters stored in checkpoint *ckpt*
    (no sphere pre-fit: the weights come from the file)."""
    model = Model(without_sphere_prefit(cfg), K, c2w)
    state = dict(np.load(ckpt))
    ns = jit()
    params = {}
    for k, v in model.params().items():
        key = f"param/{k}"
        if key not in state:
            raise InvRenderError(f"{ckpt}: no {key}; the checkpoint was written by another version or config")
        arr = np.asarray(state[key], np.float32)
        params[k] = ns.TensorXf(arr.reshape(v.shape)) if isinstance(v, ns.TensorXf) else ns.Float(arr.ravel())
    model.load_params(params)
    return model


def _truncate_log(log_path: Path, last_iter: int) -> None:
    """Keep the records of *log_path* up to step *last_iter*: a run stopped without a final
    checkpoint (killed, or out of memory) had logged steps past its last one, which the resumed
    run logs again. A line cut short by the stop is dropped too."""
    if not log_path.exists():
        return
    kept = []
    for line in log_path.read_text().splitlines():
        try:
            step = json.loads(line).get("iter")
        except (json.JSONDecodeError, AttributeError):
            continue
        if not isinstance(step, (int, float)) or step <= last_iter:  # a record of no step is kept
            kept.append(line)
    with atomic_path(log_path) as tmp:
        Path(tmp).write_text("".join(k + "\n" for k in kept))


def fit(dataset, out: str | Path, cfg: RunConfig | None = None, resume: bool = False,
        quiet: bool = False, stop_after_minutes: float | None = None, iters_override: int | None = None,
        stop_at_iter: int | None = None, train_cameras: bool = False, deterministic: bool = False) -> dict:
    """Fit geometry (+ neural appearance) to *dataset* (a path or a ViewSet) into run dir *out*.

    ``iters_override`` sets the number of steps (of *cfg*, or of the saved config when
    resuming; the learning-rate and coarse-to-fine schedules follow it). ``stop_at_iter``
    ends this session early at that step (checkpointed, resumable), as a Ctrl-C would.
    *train_cameras* turns the training poses' refinement on and *deterministic* the one-thread
    run, on top of *cfg* or, when resuming, of the saved config from the checkpoint onwards
    (written into the run's ``config.json``; the pose corrections start at zero where the
    checkpoint has none).
    Returns the final metrics dict (also written to ``metrics.json``)."""
    import drjit as dr

    from ..data.image_io import write_png
    from ..data.resample import block_mean, resample_viewset

    ns = jit()
    out = Path(out)
    t_start = time.perf_counter()
    if resume:
        if not (out / "config.json").exists():
            raise InvRenderError(f"--resume: {out}/config.json not found; start the run without --resume")
        saved = read_json(out / "config.json")
        cfg = RunConfig.from_dict(saved["config"])
        # extend (or shorten) a resumed run, the schedule following; refine its poses from here on
        cfg = apply_overrides(cfg, iters=iters_override, train_cameras=train_cameras, deterministic=deterministic)
        dataset = dataset if dataset is not None else saved["dataset"]
    cfg = cfg or RunConfig()
    if not resume:  # a new run: the overrides replace the config's values
        cfg = apply_overrides(cfg, iters=iters_override, train_cameras=train_cameras, deterministic=deterministic)
    if not resume and out.exists() and any(out.iterdir()):
        raise InvRenderError(f"{out} exists and is not empty; use --resume to continue it or choose another --out")
    vs = cfg.data.load(dataset)
    if vs.factor is not None and cfg.data.factor != vs.factor:  # the LLFF folder picked: every reload reads it
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, factor=vs.factor))
    vs = resample_viewset(vs, cfg.data.downscale if cfg.data.downscale > 1 else None, cfg.data.res or None)
    if resume:  # the views go on being split by position: another capture would mix them up
        from .evaluate import require_fitted_dataset

        require_fitted_dataset(out, vs)
        # one write, once the capture is known to be the run's: the overrides, and the LLFF
        # factor read by a run made before [data] factor
        if cfg != RunConfig.from_dict(saved["config"]):
            saved["config"] = cfg.to_dict()
            write_json(out / "config.json", saved)
    train, held = holdout_split(vs.n_views, cfg.data.holdout_every)
    if not train:
        raise InvRenderError(f"{vs.root}: no training views left after holding out every {cfg.data.holdout_every}th")
    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    (out / "previews").mkdir(exist_ok=True)
    if not resume:
        write_json(out / "config.json", {"dataset": str(Path(vs.root).resolve()), "config": cfg.to_dict()})
        import mitsuba as mi

        write_json(out / "meta.json", {
            "git": git_hash(), "mitsuba": mi.__version__, "drjit": dr.__version__, "variant": mi.variant(),
            "dataset": str(vs.root), "format": vs.format, "train_views": [vs.view_ids[i] for i in train],
            "heldout_views": [vs.view_ids[i] for i in held], "resolution": list(vs.resolution),
            "scale_mat": vs.scale_mat.tolist(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        })

    # ---------------------------------------------------------------- data pyramid (training views only)
    fc = cfg.fit
    imgs, msks = vs.images[train], vs.masks[train]
    levels = []
    n_levels = len(fc.coarse_to_fine) + 1
    for li in range(n_levels):
        f = 2 ** (n_levels - 1 - li)
        if f > 1 and (vs.resolution[0] // f < 8 or vs.resolution[1] // f < 8):
            f = 1
        levels.append(_Level(block_mean(imgs, f) if f > 1 else imgs,
                             (block_mean(msks.astype(np.float32), f) >= 0.5) if f > 1 else msks, f,
                             fc.rgb_boundary_px))

    threads_before = dr.thread_count()
    if fc.deterministic:  # before the model: its sphere pre-fit accumulates gradients too
        dr.set_thread_count(1)
    try:  # a failure before the loop (a bad checkpoint) must not leave Dr.Jit on one thread
        resumed = resume
        ckpts = sorted((out / "checkpoints").glob("ckpt-*.npz")) if resume else []
        if resume and not ckpts:  # stopped before its first checkpoint (Ctrl-C in the sphere pre-fit)
            import warnings

            warnings.warn(f"--resume: {out}/checkpoints has no checkpoint yet; starting the run from step 0 with "
                          f"its config.json")
            resume = False
        t_init = time.perf_counter()
        model = Model(without_sphere_prefit(cfg) if resume else cfg, vs.K[train], vs.c2w[train])
        # the sphere pre-fit runs lazily: finish it here, so the first step's time is the step's
        dr.eval(*model.params().values())
        dr.sync_thread()
        init_s = time.perf_counter() - t_init
        opt = Adam(model.params(), lr=fc.lr, eps=1e-12)
        for k in opt.params:
            if k.startswith("cam/"):
                opt.lr_scale[k] = fc.camera_lr / fc.lr
        start_it = 0
        if resume:
            state = _with_new_cameras(dict(np.load(ckpts[-1])), opt.params, ckpts[-1])
            opt.load_numpy(state)
            start_it = int(state["iteration"])
        model.load_params(opt.params)
    except BaseException:
        dr.set_thread_count(threads_before)
        raise

    def save_checkpoint(it: int) -> Path:
        path = out / "checkpoints" / f"ckpt-{it:07d}.npz"
        save_npz(path, {"iteration": np.array(it), **opt.state_numpy()})
        return path

    log_path = out / "log.jsonl"
    if resumed:  # records logged after the checkpoint resumed from (or step 0) are done again: drop them
        _truncate_log(log_path, start_it)
    history = []
    interrupted = StopOnSigint()
    limit_min = stop_after_minutes if stop_after_minutes is not None else fc.minutes
    from tqdm import tqdm

    bar = tqdm(total=fc.iters, initial=start_it, desc="fit", disable=quiet, unit="it", dynamic_ncols=True)
    it = start_it
    gauge_removed = [0.0, 0.0, 0.0]  # log scale, degrees, translation, summed between log records
    last_psnr = float("nan")
    compile_s = None
    try:
        while it < fc.iters:
            if interrupted.requested or (stop_at_iter is not None and it >= stop_at_iter):
                break
            if limit_min and (time.perf_counter() - t_start) / 60.0 >= limit_min:
                break
            t_it = time.perf_counter()
            frac = it / max(1, fc.iters)
            li = sum(1 for b in fc.coarse_to_fine if frac >= b)
            lv = levels[li]
            rng = np.random.default_rng([fc.seed, it])
            pix = rng.integers(0, lv.count, fc.batch_rays)
            jitter = rng.random((2, fc.batch_rays))
            v = pix // (lv.h * lv.w)
            rem = pix % (lv.h * lv.w)
            col = ((rem % lv.w) + jitter[0]) * lv.factor - 0.5
            row = ((rem // lv.w) + jitter[1]) * lv.factor - 0.5
            pix_d = ns.UInt32(pix.astype(np.uint32))
            target = dr.gather(ns.Array3f, lv.rgb, pix_d)
            gt_mask = dr.gather(ns.Bool, lv.mask, pix_d)
            colour_mask = dr.gather(ns.Bool, lv.colour_mask, pix_d)
            o, d = model.rig.rays(ns.UInt32(v.astype(np.uint32)), ns.Float(col.astype(np.float32)),
                                  ns.Float(row.astype(np.float32)))
            try:
                res = require_hits(render_rays(model.sdf, model.renderer, o, d, cfg.trace, with_min_sdf=True))  # mask loss
            except NoSurfaceHit as e:
                raise _no_surface_error(e, it, opt, out) from None
            n = fc.batch_rays
            # colour: hits inside the mask
            m_hit = dr.gather(ns.Bool, colour_mask, res.hit_index)
            t_hit = dr.gather(ns.Array3f, target, res.hit_index)
            w_hit = dr.select(m_hit, 1.0, 0.0)
            l_rgb = rgb_l1(res.rgb_hit, t_hit, w_hit, n)
            alpha = fc.mask_alpha * 2.0 ** min(fc.mask_alpha_doublings,
                                               math.floor(frac / 0.8 * (fc.mask_alpha_doublings + 1)))
            l_mask, l_eik = geometry_losses(model.sdf, res, gt_mask, alpha, n, fc.eikonal_points, rng, o, d,
                                            fc.mask_hit_point, cfg.trace)
            loss = fc.rgb_weight * l_rgb + fc.mask_weight * l_mask + fc.eikonal_weight * l_eik
            dr.backward(loss)
            warm = min(1.0, (it + 1) / max(1, fc.warmup))
            lr = fc.lr * warm * fc.lr_final_factor ** (it / max(1, fc.iters - 1))
            opt.step(lr)
            if fc.train_cameras:
                g = fix_camera_gauge(model.rig, opt)
                gauge_removed = [gauge_removed[0] + math.log(g["scale"]), gauge_removed[1] + g["rotation_deg"],
                                 gauge_removed[2] + g["translation"]]
            model.load_params(opt.params)
            it += 1
            if compile_s is None:  # compilation (or kernel-cache loads) + one step
                dr.eval(*opt.params.values())
                dr.sync_thread()
                compile_s = time.perf_counter() - t_it
                (out / "metrics.json").unlink(missing_ok=True)  # an earlier session's: written when this one ends
            if it % fc.log_every == 0 or it == fc.iters:
                w_sum = scalar(dr.sum(w_hit))
                mse = scalar(dr.sum(dr.squared_norm(dr.detach(res.rgb_hit) - t_hit) * w_hit)) / max(1.0, 3 * w_sum)
                last_psnr = 10 * math.log10(1.0 / max(mse, 1e-12))
                rec = {"iter": it, "loss": scalar(loss), "rgb": scalar(l_rgb), "mask": scalar(l_mask),
                       "eikonal": scalar(l_eik), "psnr_batch": last_psnr, "alpha": alpha, "lr": lr,
                       "level": lv.factor, "elapsed_s": time.perf_counter() - t_start}
                if fc.train_cameras:  # the whole-rig motion the gauge fix took out since the last record
                    rec["camera_gauge_removed"] = {"log_scale": gauge_removed[0], "rotation_deg": gauge_removed[1],
                                                   "translation": gauge_removed[2]}
                    gauge_removed = [0.0, 0.0, 0.0]
                history.append(rec)
                with open(log_path, "a") as fh:
                    fh.write(json.dumps(rec) + "\n")
                bar.set_postfix(loss=f"{rec['loss']:.4f}", psnr=f"{last_psnr:.2f}", lvl=lv.factor)
            bar.update(1)
            if it % fc.checkpoint_every == 0:
                save_checkpoint(it)
            if fc.preview_every and it % fc.preview_every == 0 and held:
                _write_preview(model, vs, train, held[0], out / "previews" / f"iter-{it:07d}.png", write_png)
    finally:
        bar.close()
        interrupted.restore()
        dr.set_thread_count(threads_before)
    save_checkpoint(it)
    fit_seconds = time.perf_counter() - t_start
    # ---------------------------------------------------------------- outputs
    mesh_path = export_mesh(model, vs, out / "mesh.ply", fc.mesh_resolution)
    if held:
        _write_preview(model, vs, train, held[0], out / "previews" / f"iter-{it:07d}.png", write_png)
    metrics = {"iterations": it, "fit_seconds": fit_seconds, "init_seconds": init_s, "first_step_seconds": compile_s,
               "interrupted": interrupted.requested and it < fc.iters, "mesh": str(mesh_path), "history": history}
    write_json(out / "metrics.json", metrics)
    if interrupted.requested:
        raise KeyboardInterrupt
    return metrics


def finetune_poses(run: str | Path, out: str | Path, steps: int, camera_lr: float = 3e-3,
                   corrections: tuple[np.ndarray, np.ndarray] | None = None, quiet: bool = True) -> dict:
    """A copy of *run* in *out* (which must not exist) whose geometry stage goes on for
    *steps* more steps with the training views' poses refined (``train_cameras``) at
    *camera_lr*, from the run's last geometry checkpoint: the corrections start at zero, or
    at the run's own when it refined them. Its material and light are copied as they were
    fitted (on the old geometry; :func:`invrender.optim.material.finetune_material` fits
    them again). A fit made through mis-posed views is a compromise between them, which a
    camera refined against it alone cannot undo. 3e-3 and not ``FitConfig.camera_lr`` (1e-4,
    IDR's rate, for a whole fit): 500 steps take the full-mode ``knot`` pose error's training
    cameras from 2.43 to 0.97 px (docs/benchmarks.md, thirty-third session). But the geometry
    stays broken where the views disagreed: the diagnosis fits a ``pose_error`` verdict's
    captures again instead (:func:`refit_with_cameras`; held-out gap closed 0.79-0.82 against
    0.21-0.34 with this, the thirty-fourth session); ``scripts/pose_finetune_study.py`` runs
    both. *corrections*: ``(omega, tau)``, each ``[n_train, 3]``
    (:class:`~invrender.camera.CameraRig`'s convention), to start from instead. Returns the
    fit's metrics; Ctrl-C stops it as it stops the geometry stage."""
    import shutil

    run, out = Path(run), Path(out)
    if out.exists():
        raise InvRenderError(f"{out} exists: the fine-tuned copy of {run} needs a new directory")
    if steps < 1:
        raise InvRenderError(f"the pose fine-tune needs at least one step, not {steps}")
    ckpts = sorted((run / "checkpoints").glob("ckpt-*.npz"))
    if not ckpts:
        raise InvRenderError(f"{run}/checkpoints: no geometry checkpoint to fine-tune; run the geometry stage first "
                             f"(`invrender fit DATASET --out {run}`)")
    saved = read_json(run / "config.json")
    last = ckpts[-1].name
    shutil.copytree(run, out, ignore=lambda d, names: [n for n in names if n == "previews" or (
        Path(d) == run / "checkpoints" and n.startswith("ckpt-") and n != last)])
    (out / "previews").mkdir()
    state = dict(np.load(out / "checkpoints" / last))
    if corrections is not None:  # else the run's own, or zero where it had none (fit's resume)
        n_train = len(read_json(run / "meta.json")["train_views"])
        for k, name in enumerate(("camera.omega", "camera.tau")):
            start = np.asarray(corrections[k]).reshape(-1)
            if start.shape != (3 * n_train,):
                raise InvRenderError(f"{name} corrections of shape {np.shape(corrections[k])} for {n_train} "
                                     f"training views of {run}: give [{n_train}, 3]")
            state[f"param/cam/{name}"] = start.astype(np.float32)
            state[f"adam.m/cam/{name}"] = np.zeros(3 * n_train, np.float32)
            state[f"adam.v/cam/{name}"] = np.zeros(3 * n_train, np.float32)
        save_npz(out / "checkpoints" / last, state)
    saved["config"]["fit"].update(camera_lr=camera_lr)
    write_json(out / "config.json", saved)
    return fit(None, out, resume=True, iters_override=int(state["iteration"]) + steps, train_cameras=True,
               quiet=quiet)


def refit_with_cameras(run: str | Path, out: str | Path, iters: int, camera_lr: float = 1e-3,
                       material_iters: int = 300, dataset=None, quiet: bool = True) -> dict:
    """A new run in *out* (which must not exist): the captures *run* was fitted to (or
    *dataset*, the same captures elsewhere) fitted again from scratch with the run's
    configuration, but *iters* geometry steps with the training views' poses refined
    (``train_cameras``) at *camera_lr*, and then its material stage with the run's material
    configuration for *material_iters* steps. This is the diagnosis's refit of a
    ``pose_error`` verdict. A fit made through mis-posed views breaks up where the views
    disagree (the full-mode ``knot`` pose error 1x: a surface torn into flakes by step 1000),
    and going on from it with the cameras refined does not mend it (500 steps: the training
    cameras 2.43 -> 0.97 px, the held-out gap closed 0.21-0.34); refitted with the poses
    refined from the start, the training cameras end at 0.19-0.30 px and the extension closes
    0.79-0.82 of the held-out gap (docs/benchmarks.md, thirty-fourth session). Returns ``{"geometry":
    fit metrics, "material": material metrics}``; Ctrl-C stops it as it stops a fit."""
    from .material import fit_material, material_config_of

    run, out = Path(run), Path(out)
    if out.exists():
        raise InvRenderError(f"{out} exists: the refit of {run} needs a new directory")
    if iters < 1 or material_iters < 1:
        raise InvRenderError(f"the refit needs at least one geometry and one material step, not {iters} and "
                             f"{material_iters}")
    saved = read_json(run / "config.json")
    cfg = RunConfig.from_dict(saved["config"], f"{run}/config.json")
    cfg = dataclasses.replace(cfg, fit=dataclasses.replace(cfg.fit, iters=iters, train_cameras=True,
                                                           camera_lr=camera_lr))
    mc = dataclasses.replace(material_config_of(run), iters=material_iters)
    geometry = fit(dataset if dataset is not None else saved["dataset"], out, cfg, quiet=quiet)
    return {"geometry": geometry, "material": fit_material(out, dataset, mc=mc, quiet=quiet)}


def _no_surface_error(e: Exception, it: int, opt, out: Path, stage: str = "geometry") -> InvRenderError:
    """The error for a training batch of *stage* that no ray of hits: why, and how to go on."""
    bad = [k for k, v in opt.params.items() if not np.isfinite(np.array(v)).all()]
    why = (f"the parameters {', '.join(bad)} are not finite" if bad else
           "the SDF has no surface the cameras see (check the dataset's cameras and scale_mat, or the "
           "[sdf] initial sphere)")
    if stage == "geometry":
        ckpts = sorted((out / "checkpoints").glob("ckpt-*.npz"))
        then = (f"; its last checkpoint is {ckpts[-1].name}: `invrender fit --resume --out {out}` goes on from there"
                if ckpts else "")
    else:
        then = f"; the {stage} stage starts from the fitted geometry ({out}/mesh.ply): fit it again if it is empty"
    return InvRenderError(f"{out}: {stage} step {it + 1}: {e}: {why}{then}")


def save_npz(path: Path, arrays: dict) -> None:
    """Write a checkpoint atomically (a crash never leaves a truncated newest file)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def fix_camera_gauge(rig, opt) -> dict:
    """After a step of pose refinement, remove the corrections' common motion
    (:func:`invrender.camera.pinhole.remove_rig_motion`): the written cameras fix the frame
    and scale of the fit, which photos alone leave free. Returns the motion removed."""
    ns = jit()
    om, ta = opt.params["cam/camera.omega"], opt.params["cam/camera.tau"]
    om_new, ta_new, removed = rig.fix_gauge(np.array(om), np.array(ta))
    opt.replace("cam/camera.omega", ns.Float(om_new.astype(np.float32).ravel()))
    opt.replace("cam/camera.tau", ns.Float(ta_new.astype(np.float32).ravel()))
    return removed


def geometry_losses(sdf, res, gt_mask, alpha: float, n_rays: int, eikonal_points: int, rng, o, d,
                    hit_point: str = "deepest", trace_cfg: TraceConfig | None = None):
    """IDR's mask loss (every ray in the sphere that is not a hit inside the mask: a miss at
    its minimal-SDF point, a hit outside the mask where *hit_point* says) and the eikonal
    loss (half uniform in [-1, 1]^3, half near the batch's hits) for a batch rendered by
    :func:`render_rays`.

    ``o``, ``d``: the batch's rays (differentiable). As in IDR, the mask-loss points are
    ``o + t d`` with only ``t`` detached, so the silhouettes pull on the cameras too (camera
    refinement); the traced points (``res.x_trace``, detached) have the same values but no
    camera gradient. ``hit_point``: see :attr:`FitConfig.mask_hit_point`."""
    import drjit as dr

    ns = jit()
    t = res.t
    if hit_point == "deepest":
        t = _deepest_t(sdf, res, gt_mask, o, d, trace_cfg or TraceConfig())
    elif hit_point != "surface":
        raise InvRenderError(f"fit.mask_hit_point={hit_point!r}: use 'surface' or 'deepest'")
    sel = dr.compress(~(res.hit & gt_mask) & res.in_sphere)
    if dr.width(sel) > 0:
        x_sel = dr.gather(ns.Array3f, o, sel) + dr.gather(ns.Float, t, sel) * dr.gather(ns.Array3f, d, sel)
        f_sel = sdf.distance(x_sel)
        l_mask = mask_loss(f_sel, dr.gather(ns.Bool, gt_mask, sel), opaque(alpha), n_rays)
    else:
        l_mask = ns.Float(0.0)
    n_uni = eikonal_points // 2
    pts = array3f(rng.uniform(-1.0, 1.0, (3, n_uni)))
    n_hit = dr.width(res.hit_index)
    if n_hit > 0:
        k = min(n_hit, eikonal_points - n_uni)
        near = dr.gather(ns.Array3f, dr.detach(res.x_hit), ns.UInt32(rng.integers(0, n_hit, k).astype(np.uint32)))
        near = near + array3f(rng.normal(0.0, 0.02, (3, k)))
        pts = ns.Array3f(*[concat_flat([pts[i], near[i]]) for i in range(3)])
    return l_mask, eikonal_loss(sdf(pts, with_gradient=True).gradient)


DEEPEST_REFINE_SAMPLES = 16
"""Second-pass samples of the deepest-point search (:func:`_deepest_t`): a ray that enters
the surface between two of the ``n_samples`` coarse samples is found within 1/8 spacing."""


def _deepest_t(sdf, res, gt_mask, o, d, trace_cfg: TraceConfig):
    """``res.t`` with the rays that hit outside the mask moved to their minimal f beyond the hit
    (detached; the coarse samples include the hit, f = 0, so the point is never outside)."""
    import drjit as dr

    ns = jit()
    t = ns.Float(dr.detach(res.t))
    out = dr.compress(res.hit & ~gt_mask)
    if dr.width(out) > 0:
        od, dd = dr.detach(o), dr.detach(d)
        _, _, t_far = ray_sphere(od, dd, trace_cfg.bound_radius)
        dr.scatter(t, min_sdf_along(sdf, od, dd, t, t_far, out, trace_cfg, DEEPEST_REFINE_SAMPLES), out)
    dr.eval(t)
    return t


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


class StopOnSigint:
    """Ctrl-C sets :attr:`requested` instead of raising ``KeyboardInterrupt``, so that a
    fitting loop can finish its step, save what it has and then raise it itself; a second
    Ctrl-C raises at once. :meth:`restore` (or leaving a ``with`` block) puts the earlier
    handler back. Installed only in the main thread, the one Python delivers signals to;
    elsewhere it is inert."""

    def __init__(self) -> None:
        self.requested = False
        self._installed = _main_thread()
        self._old = signal.signal(signal.SIGINT, self._on_sigint) if self._installed else None

    def _on_sigint(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("invrender: stopping after this step and saving it (Ctrl-C again to abort)", file=sys.stderr,
              flush=True)

    def restore(self) -> None:
        if self._installed:
            # None: the earlier handler was not set from Python; Python's own is the closest
            signal.signal(signal.SIGINT, self._old if self._old is not None else signal.default_int_handler)
            self._installed = False

    def __enter__(self) -> "StopOnSigint":
        return self

    def __exit__(self, *exc) -> None:
        self.restore()


def export_mesh(model: Model, vs, path: Path, resolution: int) -> Path:
    """Marching cubes of the fitted SDF -> ``mesh.ply`` in the dataset's world coordinates."""
    import trimesh

    from ..geometry.mesh import extract_mesh, network_numpy_sdf

    try:
        verts, faces = extract_mesh(network_numpy_sdf(model.sdf), resolution, bound=1.0, lipschitz=2.0)
    except ValueError as e:
        raise InvRenderError(f"cannot extract a mesh from the fitted SDF: {e}") from None
    verts_world = vs.to_world(verts)
    with atomic_path(path) as tmp:
        trimesh.Trimesh(verts_world, faces, process=False).export(tmp, file_type="ply")
    return path


def _write_preview(model: Model, vs, train, view_pos: int, path: Path, write_png) -> None:
    """photo | render | normals of a held-out view (its own camera, not in the rig)."""
    h, w = vs.resolution
    r = model.render_camera(vs.K[view_pos], vs.c2w[view_pos], h, w)
    photo = linear_to_srgb(vs.images[view_pos])
    normals = (r["normal"] * 0.5 + 0.5) * r["hit"][..., None]
    write_png(path, encoded=np.concatenate([photo, r["rgb_srgb"], normals], axis=1))
