"""How close `pose_error`'s refined cameras come to the true ones of a synthetic capture.

    python scripts/refined_camera_error.py CASE DIAGNOSIS [DIAGNOSIS ...]

CASE is an `invrender synth` capture (its `gt/scene.json` holds the true and the written
cameras, `gt/mesh.ply` the true surface); DIAGNOSIS an `invrender diagnose` output of it
with `pose_error` among its effects (`DIAGNOSIS/pose_error/cameras.npz`). Prints, per
diagnosis, the mean reprojection of the true surface's vertices (every 20th) through the
written and through the refined cameras against the true ones (px, mean over the views and
its median view), and the cameras' rotation error (degrees).
"""
import json
import sys
from pathlib import Path

import numpy as np
import trimesh

import invrender  # noqa: F401  (sets up Dr.Jit's libLLVM before anything imports it)
from invrender import load_dataset
from invrender.data.viewset import decompose_projection, project_points


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    case = Path(sys.argv[1])
    vs = load_dataset(case)
    meta = json.loads((case / "gt" / "scene.json").read_text())
    S_inv = np.linalg.inv(vs.scale_mat)
    c2w_true = np.array([S_inv @ np.array(c) for c in meta["c2w_true"]])
    for c in c2w_true:  # the normalisation's scale off the rotation
        c[:3, :3] /= np.cbrt(np.linalg.det(c[:3, :3]))
    c2w_true = c2w_true[vs.view_ids]
    pts = vs.to_normalized(np.asarray(trimesh.load(case / "gt" / "mesh.ply", process=False).vertices))[::20]

    def reproj(c2w):
        return np.array([np.linalg.norm(project_points(pts, vs.K[v], np.linalg.inv(c2w[v]))[0]
                                        - project_points(pts, vs.K[v], np.linalg.inv(c2w_true[v]))[0], axis=1).mean()
                         for v in range(vs.n_views)])

    def rot_err(c2w):
        return np.array([np.degrees(np.arccos(np.clip((np.trace(c2w[v][:3, :3].T @ c2w_true[v][:3, :3]) - 1) / 2, -1, 1)))
                         for v in range(vs.n_views)])

    written = reproj(vs.c2w)
    print(f"written: reprojection {written.mean():.3f} px (median view {np.median(written):.3f}), "
          f"rotation {rot_err(vs.c2w).mean():.3f} deg")
    for diag in sys.argv[2:]:
        with np.load(Path(diag) / "pose_error" / "cameras.npz") as npz:
            refined = np.array([decompose_projection(npz[f"world_mat_{n}"] @ npz[f"scale_mat_{n}"])[1] for n in vs.view_ids])
        r = reproj(refined)
        print(f"{diag}: reprojection {r.mean():.3f} px (median view {np.median(r):.3f}; "
              f"{(r < written).sum()} of {len(r)} views closer than written), rotation {rot_err(refined).mean():.3f} deg")


if __name__ == "__main__":
    main()
