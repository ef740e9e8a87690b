"""Evaluation of a geometry run (``invrender eval RUN DATASET``).

* Chamfer-L1 between the run's ``mesh.ply`` and the dataset's ``gt/mesh.ply``, in scene
  units and in units of the bounding-sphere radius (``scale_mat``);
* on the held-out views (never used in fitting): PSNR (whole image, and inside the mask),
  SSIM, mask IoU, the outline offset (px by which the render's outline lies outside the
  mask's, signed) and the mean angle between rendered and ground-truth normals.
Results go to ``RUN/eval.json``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..config import read_json, write_json
from ..errors import InvRenderError
from .trainer import Model, RunConfig, holdout_split, model_from_checkpoint


def read_run_config(run: str | Path) -> RunConfig:
    """The resolved configuration a run was made with (its ``config.json``)."""
    cfg_path = Path(run) / "config.json"
    if not cfg_path.exists():
        raise InvRenderError(f"{run}: not a run directory (no config.json); run `invrender fit` first")
    return RunConfig.from_dict(read_json(cfg_path)["config"], where=str(cfg_path))


def require_fitted_dataset(run: str | Path, vs) -> None:
    """An :class:`InvRenderError` unless the (resampled) ViewSet *vs* has the views, resolution
    and normalisation that ``RUN/meta.json`` recorded when the run was fitted: the held-out
    views eval scores are only held out on those captures (another dataset was scored silently)."""
    meta = read_json(Path(run) / "meta.json") if (Path(run) / "meta.json").exists() else None
    if meta is None:
        return
    ids = sorted(meta.get("train_views", []) + meta.get("heldout_views", []))
    what = []
    if ids and sorted(int(i) for i in vs.view_ids) != ids:
        what.append(f"views {list(vs.view_ids)[:6]}... ({vs.n_views}) against {ids[:6]}... ({len(ids)})")
    if meta.get("resolution") and list(vs.resolution) != list(meta["resolution"]):
        what.append(f"resolution {list(vs.resolution)} against {meta['resolution']}")
    if meta.get("scale_mat") is not None and not np.allclose(vs.scale_mat, np.asarray(meta["scale_mat"]),
                                                             rtol=1e-5, atol=1e-6 * abs(vs.scale_mat[0, 0])):
        what.append("another scale_mat (the object's bounding sphere)")
    if what:
        raise InvRenderError(f"{vs.root} does not load as the dataset {run} was fitted to ({meta.get('dataset')}): "
                             f"{'; '.join(what)}; give the captures the run was fitted to (if they are, a newer "
                             f"loader reads them differently: fit them again)")


STAGE_FILES = {"geometry": ("config.json", "metrics.json"),
               "material": ("material_config.json", "material_metrics.json"),
               "joint": ("joint_log.jsonl", "joint_metrics.json")}
"""Per stage of a run: (the file that shows it was begun, the metrics it writes when it ends)."""


def _read_json(path: Path) -> dict | None:
    """The JSON object in *path*, or None where it is missing or unreadable (a write cut short)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def stage_status(run: str | Path) -> dict[str, str]:
    """How each stage *run* has ended: ``"complete"``; ``"interrupted"`` (stopped by Ctrl-C:
    the steps done were written, its metrics say ``"interrupted": true``); or
    ``"unfinished"`` (begun, no readable metrics: it crashed, was killed or is still running).
    Stages not begun are left out. A transferred run reports the stages of the runs it was
    made from (its ``transfer.json``)."""
    run = Path(run)
    if (run / "transfer.json").exists():
        return dict((_read_json(run / "transfer.json") or {}).get("source_stages", {}))
    status = {}
    for stage, (begun, ended) in STAGE_FILES.items():
        if (run / begun).exists():
            metrics = _read_json(run / ended)
            status[stage] = ("unfinished" if metrics is None
                             else "interrupted" if metrics.get("interrupted") else "complete")
    return status


def finish_hint(run: str | Path, stage: str) -> str:
    """How to finish *stage* of *run*: the command, with the settings the stage was begun with."""
    run = Path(run)
    transfer = _read_json(run / "transfer.json") if (run / "transfer.json").exists() else None
    if transfer is not None:
        src = transfer.get("geometry_run" if stage == "geometry" else "material_run", "the source run")
        return f"finish it in {src}, the run it was transferred from, and transfer again"
    if stage == "geometry":
        return f"run `invrender fit --resume --out {run}` (it fits the material stage again on the finished geometry)"
    if stage == "material":
        mc = _read_json(run / "material_config.json") or {}
        flags = f" --iters {mc['iters']}" if "iters" in mc else ""
        if mc.get("specular_model", "sg_product") != "sg_product":
            flags += f" --specular-model {mc['specular_model']}"
        return f"run `invrender fit --out {run} --stage material{flags}` (it fits the stage again from the start)"
    joint = _read_json(run / "joint_metrics.json") or {}
    left = joint.get("iters_planned", 0) - joint.get("iterations", 0)
    flags = f" --iters {left}" if joint.get("interrupted") and left > 0 else ""
    return f"run `invrender fit --out {run} --stage joint{flags}` (it goes on from the run as it is)"


_WARNED: set = set()
"""(run, stage, status, transferred) already warned about in this process."""


def warn_stopped_stages(run: str | Path, stages: tuple[str, ...]) -> dict[str, str]:
    """Warn (``warnings.warn``, once per run, stage and status in a process) for each of
    *stages* that *run* began and did not end, with the command that finishes it
    (:func:`finish_hint`); returns :func:`stage_status`."""
    import warnings

    status = stage_status(run)
    transferred = (Path(run) / "transfer.json").exists()
    for stage in stages:
        how = status.get(stage, "complete")
        key = (str(Path(run).resolve()), stage, how, transferred)
        if how == "complete" or key in _WARNED:
            continue
        _WARNED.add(key)
        if how == "interrupted":
            what = f"the {stage} stage was stopped by Ctrl-C; the steps it did are used"
        elif stage == "joint":
            what = ("the joint stage did not finish (no joint_metrics.json: it crashed, was killed or is still "
                    "running); it saves its steps only at its end, so the run is as the stages before it left it")
        else:
            what = (f"the {stage} stage did not finish (no {STAGE_FILES[stage][1]}: it crashed, was killed or is "
                    f"still running); its last checkpoint is used")
        if transferred:
            what = "in the run it was transferred from, " + what
        warnings.warn(f"{run}: {what}. To finish it, {finish_hint(run, stage)}", stacklevel=3)
    return status


def load_run(run: str | Path, vs, cfg: RunConfig | None = None) -> tuple[RunConfig, Model]:
    """Rebuild the model of *run* from its config and latest checkpoint, for the views of *vs*
    (already resampled as in the run)."""
    run = Path(run)
    cfg = cfg or read_run_config(run)
    ckpts = sorted((run / "checkpoints").glob("ckpt-*.npz"))
    if not ckpts:
        raise InvRenderError(f"{run}/checkpoints: no checkpoint")
    warn_stopped_stages(run, ("geometry",))
    train, _ = holdout_split(vs.n_views, cfg.data.holdout_every)
    return cfg, model_from_checkpoint(cfg, vs.K[train], vs.c2w[train], ckpts[-1])


def evaluate(run: str | Path, dataset, spp: int = 4, quiet: bool = False, edge_spp: int = 64) -> dict:
    """Evaluate *run* against *dataset* (path or ViewSet); returns and writes ``eval.json``.

    Held-out views are rendered with *spp* stratified rays per pixel, and silhouette pixels
    again with *edge_spp* (0: off), see :meth:`Model.render_view`."""
    import trimesh

    from ..data.image_io import linear_to_srgb, read_exr
    from ..data.resample import resample_viewset
    from ..metrics import chamfer_l1, iou, normal_angle_deg, outline_offset_px, psnr, sample_surface, ssim

    if spp not in (1, 4, 9, 16):
        raise InvRenderError(f"--spp {spp}: use 1 (pixel centres), 4, 9 or 16 (a stratified grid in each pixel)")
    if edge_spp and (edge_spp <= spp or round(edge_spp ** 0.5) ** 2 != edge_spp):
        raise InvRenderError(f"--edge-spp {edge_spp}: use 0 (off) or a square number of rays above --spp {spp} "
                             f"(16, 25, 36, 49, 64, ...), a stratified grid in each silhouette pixel")
    run = Path(run)
    cfg = read_run_config(run)
    vs_full = cfg.data.load(dataset)
    vs = resample_viewset(vs_full, cfg.data.downscale if cfg.data.downscale > 1 else None, cfg.data.res or None)
    require_fitted_dataset(run, vs)
    cfg, model = load_run(run, vs, cfg)
    _, held = holdout_split(vs.n_views, cfg.data.holdout_every)
    result: dict = {"run": str(run), "dataset": str(vs.root), "heldout_views": [vs.view_ids[i] for i in held],
                    "spp": spp, "edge_spp": edge_spp}

    radius = float(np.cbrt(abs(np.linalg.det(vs.scale_mat[:3, :3]))))
    mesh_path = run / "mesh.ply"
    gt_mesh = vs.gt_dir / "mesh.ply" if vs.gt_dir is not None else None
    if mesh_path.exists() and gt_mesh is not None and gt_mesh.exists():
        a = trimesh.load(mesh_path, process=False)
        b = trimesh.load(gt_mesh, process=False)
        pa = sample_surface(np.asarray(a.vertices), np.asarray(a.faces), 200_000, seed=0)
        pb = sample_surface(np.asarray(b.vertices), np.asarray(b.faces), 200_000, seed=1)
        ch = chamfer_l1(pa, pb)
        result["chamfer_l1_world"] = ch["chamfer_l1"]
        result["chamfer_l1_radius"] = ch["chamfer_l1"] / radius
        result["accuracy_radius"] = ch["accuracy"] / radius
        result["completeness_radius"] = ch["completeness"] / radius
        result["bounding_radius_world"] = radius

    per_view = []
    h, w = vs.resolution
    for pos in held:
        r = model.render_camera(vs.K[pos], vs.c2w[pos], h, w, spp=spp, edge_spp=edge_spp)
        photo = linear_to_srgb(vs.images[pos])
        pred = np.clip(r["rgb_srgb"], 0, 1)
        m = vs.masks[pos]
        rec = {"view": vs.view_ids[pos], "psnr": psnr(pred, photo), "psnr_masked": psnr(pred, photo, m),
               "ssim": ssim(pred, photo), "mask_iou": iou(r["hit"] >= 0.5, m),
               "outline_offset_px": outline_offset_px(r["hit"], m)}
        if vs.gt_dir is not None and (vs.gt_dir / "normal").is_dir() and not cfg.data.downscale > 1 and not cfg.data.res:
            gt_n = read_exr(vs.gt_dir / "normal" / f"{vs.view_name(pos)}.exr")
            both = m & (r["hit"] >= 0.999)
            if both.any():  # gt/normal is in the dataset's world frame, the model's normals in the normalised one
                n_world = r["normal"][both] @ np.linalg.inv(vs.scale_mat[:3, :3])  # (S^-T n) as rows
                n_world /= np.maximum(np.linalg.norm(n_world, axis=-1, keepdims=True), 1e-12)
                rec["normal_error_deg"] = float(normal_angle_deg(n_world, gt_n[both]).mean())
        per_view.append(rec)
    if per_view:
        for key in ("psnr", "psnr_masked", "ssim", "mask_iou", "outline_offset_px", "normal_error_deg"):
            vals = [p[key] for p in per_view if key in p]
            if vals:
                result[key] = float(np.mean(vals))
    result["per_view"] = per_view
    write_json(run / "eval.json", result)
    return result
