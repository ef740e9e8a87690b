"""A summary of a loaded :class:`ViewSet`: what it holds and whether it is usable."""

from __future__ import annotations

import numpy as np

from .viewset import ViewSet

GT_ENTRIES = ("mesh.ply", "envmap.exr", "albedo", "roughness", "metallic", "normal", "depth", "effect", "scene.json")


def _range(x) -> tuple[float, float]:
    return float(np.min(x)), float(np.max(x))


def summarize(vs: ViewSet) -> dict:
    """A plain dict describing *vs*: ``format``, ``root``, ``n_views``, ``resolution`` (H, W),
    ``intrinsics`` (fx, fy, cx, cy as (min, max)), ``camera_distance`` (from the object centre,
    i.e. the normalised origin, (min, max) in ``normalized`` and ``world`` units),
    ``object_sphere_world`` (centre, radius), ``mask_coverage`` (mean, min fraction),
    ``ground_truth`` (present, dir, files), ``images`` ("hdr" or "8-bit"), ``warnings``,
    ``usable`` and ``reasons`` (why not)."""
    H, W = vs.resolution
    scale = float(np.cbrt(abs(np.linalg.det(vs.scale_mat[:3, :3]))))
    dist = np.linalg.norm(vs.camera_centers, axis=1)          # [n_views]
    coverage = vs.masks.mean(axis=(1, 2))                      # [n_views]
    gt_files = [e for e in GT_ENTRIES if vs.gt_dir is not None and (vs.gt_dir / e).exists()]

    reasons = []
    if vs.n_views < 2:
        reasons.append(f"only {vs.n_views} view(s); need at least 2")
    origin = np.zeros((1, 3))
    for i, vid in enumerate(vs.view_ids):
        uv, z = vs.project(origin, i)
        if z[0] <= 0:
            reasons.append(f"view {vid}: the object centre is behind the camera")
        elif not (-0.5 <= uv[0, 0] <= W - 0.5 and -0.5 <= uv[0, 1] <= H - 0.5):
            reasons.append(f"view {vid}: the object centre projects outside the image, at "
                           f"({uv[0, 0]:.1f}, {uv[0, 1]:.1f})")
        if dist[i] <= 1.0:
            reasons.append(f"view {vid}: the camera is inside the object's bounding sphere")
    return {
        "format": vs.format,
        "root": str(vs.root),
        "n_views": vs.n_views,
        "resolution": (H, W),
        "intrinsics": {k: _range(vs.K[:, r, c]) for k, (r, c) in
                       {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items()},
        "camera_distance": {"normalized": _range(dist), "world": _range(dist * scale)},
        "object_sphere_world": {"centre": vs.scale_mat[:3, 3].tolist(), "radius": scale},
        "mask_coverage": {"mean": float(coverage.mean()), "min": float(coverage.min())},
        "ground_truth": {"present": vs.gt_dir is not None, "dir": str(vs.gt_dir) if vs.gt_dir else None,
                         "files": gt_files},
        "images": "hdr" if all(p.suffix.lower() == ".exr" for p in vs.image_paths) else "8-bit",
        "warnings": list(vs.warnings),
        "usable": not reasons,
        "reasons": reasons,
    }


def format_summary(d: dict) -> str:
    """Readable multi-line text for a :func:`summarize` dict."""
    i, cd, gt = d["intrinsics"], d["camera_distance"], d["ground_truth"]
    rng = lambda r, f=".2f": f"{r[0]:{f}}" if np.isclose(r[0], r[1]) else f"{r[0]:{f}} .. {r[1]:{f}}"  # noqa: E731
    sph = d["object_sphere_world"]
    lines = [
        f"dataset      {d['root']} ({d['format']})",
        f"views        {d['n_views']} of {d['resolution'][1]}x{d['resolution'][0]} (WxH), {d['images']} images",
        f"intrinsics   fx {rng(i['fx'])}, fy {rng(i['fy'])}, cx {rng(i['cx'])}, cy {rng(i['cy'])}",
        f"cameras      distance from object centre {rng(cd['normalized'], '.3f')} (normalised), "
        f"{rng(cd['world'], '.4g')} (world)",
        f"object       bounding sphere centre ({', '.join(f'{c:.4g}' for c in sph['centre'])}), "
        f"radius {sph['radius']:.4g} (world)",
        f"masks        coverage mean {d['mask_coverage']['mean']:.1%}, min {d['mask_coverage']['min']:.1%}",
        f"ground truth {('yes: ' + (', '.join(gt['files']) or 'empty gt/')) if gt['present'] else 'no'}",
    ]
    lines += [f"warning      {w}" for w in d["warnings"]]
    lines.append("usable       yes" if d["usable"] else "usable       NO")
    lines += [f"  - {r}" for r in d["reasons"][:10]]
    if len(d["reasons"]) > 10:
        lines.append(f"  ... and {len(d['reasons']) - 10} more")
    return "\n".join(lines)
