"""The ``neural_sdf`` Mitsuba shape: a fitted SDF in a Mitsuba scene.

Mitsuba 3.9.1 cannot call Python intersection code (no traceable Python ``mi.Shape``), so the
shape is a ``mi.Mesh`` subclass that meshes the SDF (marching cubes) when it is loaded: stock
integrators (``path``, ...) render that proxy beside ordinary shapes and emitters. The
project's integrators (:mod:`invrender.render.integrator`) find the shape in the scene and
sphere-trace the SDF itself for the exact, differentiable surface. One scene dict serves both::

    {"type": "neural_sdf", "checkpoint": "runs/knot"}        # a run directory (or a ckpt .npz inside one)

Optional keys: ``resolution`` (marching-cubes grid, default 192), ``bsdf`` (for stock
integrators; default a diffuse grey). The proxy is placed with the run's ``scale_mat``, so
it sits in the dataset's world coordinates.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InvRenderError

_REGISTERED = False
_MODELS: dict[int, object] = {}


class LoadedSDF:
    """A fitted model loaded from a run: SDF network, neural renderer, scale_mat."""

    def __init__(self, run: Path):
        from ..optim.trainer import RunConfig, model_from_checkpoint

        run = Path(run)
        ckpt = None
        if run.suffix == ".npz":
            ckpt, run = run, run.parent.parent
        cfg_path, meta_path = run / "config.json", run / "meta.json"
        if not cfg_path.exists() or not meta_path.exists():
            raise InvRenderError(f"neural_sdf: {run} is not a run directory of `invrender fit` (config.json, meta.json)")
        cfg = RunConfig.from_dict(json.loads(cfg_path.read_text())["config"])
        meta = json.loads(meta_path.read_text())
        if ckpt is None:
            ckpts = sorted((run / "checkpoints").glob("ckpt-*.npz"))
            if not ckpts:
                raise InvRenderError(f"neural_sdf: no checkpoint in {run}/checkpoints")
            ckpt = ckpts[-1]
        n_train = len(meta["train_views"])
        eye = np.tile(np.eye(4), (n_train, 1, 1))
        K = np.tile(np.eye(3), (n_train, 1, 1))
        self.model = model_from_checkpoint(cfg, K, eye, ckpt)
        self.cfg = cfg
        if "scale_mat" in meta:
            self.scale_mat = np.asarray(meta["scale_mat"], np.float64)
        else:  # runs written before meta.json carried it
            from ..data import load_dataset

            self.scale_mat = load_dataset(meta["dataset"]).scale_mat
        self.center = self.scale_mat[:3, 3].copy()
        self.radius = float(np.cbrt(abs(np.linalg.det(self.scale_mat[:3, :3]))))
        self.run = run


def register() -> None:
    """Register ``neural_sdf`` with Mitsuba (idempotent; needs the variant set)."""
    global _REGISTERED
    if _REGISTERED:
        return
    from ..variant import set_variant

    mi = set_variant()

    class NeuralSDFShape(mi.Mesh):
        def __init__(self, props):
            if "checkpoint" not in props:
                raise InvRenderError("neural_sdf: the 'checkpoint' property (a run directory) is required")
            loaded = LoadedSDF(Path(str(props["checkpoint"])))
            res = int(props["resolution"]) if "resolution" in props else 192
            from ..geometry.mesh import extract_mesh, network_numpy_sdf

            verts, faces = extract_mesh(network_numpy_sdf(loaded.model.sdf), res, bound=1.0, lipschitz=2.0)
            normals = _sdf_normals(loaded.model.sdf, verts)
            v_world = verts * loaded.radius + loaded.center
            if "bsdf" not in props:
                props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}})
            super().__init__(props.id() or "neural_sdf", len(v_world), len(faces), props,
                             has_vertex_normals=True)
            params = mi.traverse(self)
            params["vertex_positions"] = mi.Float(v_world.astype(np.float32).ravel())
            params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
            params["vertex_normals"] = mi.Float(normals.astype(np.float32).ravel())
            params.update()
            self.loaded = loaded
            _MODELS[id(self)] = loaded

    mi.register_shape("neural_sdf", lambda props: NeuralSDFShape(props))
    _REGISTERED = True


def _sdf_normals(sdf, verts: np.ndarray) -> np.ndarray:
    import drjit as dr

    from ..variant import jit

    ns = jit()
    with dr.suspend_grad():
        g = np.array(sdf(ns.Array3f(verts.T.astype(np.float32)), with_gradient=True).gradient).T
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def find_neural_sdf(scene):
    """(shape, LoadedSDF) of the first neural_sdf shape in a Mitsuba scene, or (None, None)."""
    for shape in scene.shapes():
        loaded = getattr(shape, "loaded", None)
        if loaded is not None:
            return shape, loaded
    return None, None
