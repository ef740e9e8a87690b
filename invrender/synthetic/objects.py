"""Procedural objects for synthetic captures: analytic SDFs meshed by marching cubes, and
spatially varying material fields. Pure numpy/scipy/scikit-image/trimesh.

Objects are defined in an *object frame* where they fit inside the unit sphere (``+y`` up);
the scene places them in the world with a uniform scale and a translation.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import SceneSpecError

SDF = Callable[[np.ndarray], np.ndarray]  # points [N, 3] -> signed distance [N]


# ---------------------------------------------------------------- SDF primitives and CSG
def sd_sphere(p: np.ndarray, center, radius: float) -> np.ndarray:
    return np.linalg.norm(p - np.asarray(center), axis=-1) - radius


def sd_round_box(p: np.ndarray, center, half_size, rounding: float) -> np.ndarray:
    q = np.abs(p - np.asarray(center)) - (np.asarray(half_size) - rounding)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return outside + inside - rounding


def sd_capped_cylinder_y(p: np.ndarray, center, radius: float, half_height: float) -> np.ndarray:
    q = p - np.asarray(center)
    d = np.stack([np.linalg.norm(q[:, [0, 2]], axis=-1) - radius, np.abs(q[:, 1]) - half_height], -1)
    return np.minimum(np.max(d, axis=-1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=-1)


def sd_torus_y(p: np.ndarray, center, major: float, minor: float) -> np.ndarray:
    q = p - np.asarray(center)
    r = np.linalg.norm(q[:, [0, 2]], axis=-1) - major
    return np.sqrt(r**2 + q[:, 1] ** 2) - minor


def smooth_union(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (Quilez); k = blend radius."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def subtract(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.maximum(a, -b)


# ---------------------------------------------------------------- the built-in objects
def torus_knot_sdf(p_turns: int = 2, q_turns: int = 3, tube_radius: float = 0.13, samples: int = 6000) -> SDF:
    """(p, q) torus knot tube. Distance to the curve from a dense KD-tree of curve samples
    (spacing ~3e-3: error on the SDF below 1e-5 near the surface)."""
    from scipy.spatial import cKDTree

    t = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
    r = np.cos(q_turns * t) + 2.0
    curve = np.stack([r * np.cos(p_turns * t), -np.sin(q_turns * t), r * np.sin(p_turns * t)], -1)
    curve *= (1.0 - tube_radius) / 3.0  # fit the tube inside the unit sphere
    tree = cKDTree(curve)

    def sdf(x: np.ndarray) -> np.ndarray:
        d, _ = tree.query(x, k=1, distance_upper_bound=0.5, workers=-1)
        return np.where(np.isfinite(d), d, 0.5) - tube_radius

    return sdf


def bowl_sphere_sdf(shell_radius: float = 0.9, thickness: float = 0.07, rim_height: float = 0.25,
                    ball_radius: float = 0.42) -> SDF:
    """An open hemispherical bowl holding a ball: a concavity that shows interreflection."""

    def sdf(x: np.ndarray) -> np.ndarray:
        shell = np.abs(np.linalg.norm(x, axis=-1) - shell_radius) - thickness / 2
        bowl = np.maximum(shell, x[:, 1] - rim_height)  # cut the top open
        inner = shell_radius - thickness / 2
        ball = sd_sphere(x, [0.0, -(inner - ball_radius) + 0.02, 0.0], ball_radius)
        return smooth_union(bowl, ball, 0.03)

    return sdf


def csg_statue_sdf() -> SDF:
    """A small CSG statue: rounded pedestal, column with a ring, a head with a carved notch."""

    def sdf(x_obj: np.ndarray) -> np.ndarray:
        x = x_obj / 0.88  # designed ~1.1 tall; scaled to fit the unit sphere
        base = sd_round_box(x, [0.0, -0.72, 0.0], [0.52, 0.14, 0.52], 0.05)
        column = sd_capped_cylinder_y(x, [0.0, -0.2, 0.0], 0.2, 0.42)
        ring = sd_torus_y(x, [0.0, -0.05, 0.0], 0.22, 0.06)
        head = sd_sphere(x, [0.0, 0.45, 0.0], 0.36)
        notch = sd_round_box(x, [0.0, 0.52, 0.36], [0.4, 0.08, 0.16], 0.03)
        body = smooth_union(smooth_union(base, column, 0.08), ring, 0.04)
        return 0.88 * smooth_union(body, subtract(head, notch), 0.1)

    return sdf


def blob_sdf(radius: float = 0.75, bump: float = 0.08, frequency: float = 3.0) -> SDF:
    """A sphere with smooth bumps (a "sphere-like" object for quick geometry tests). The
    bump term is divided by the Lipschitz bound so the field stays a distance bound."""
    lipschitz = 1.0 + bump * frequency * np.sqrt(3.0)

    def sdf(x: np.ndarray) -> np.ndarray:
        bumps = np.sin(frequency * x[:, 0]) * np.sin(frequency * x[:, 1] + 0.5) * np.sin(frequency * x[:, 2] + 1.0)
        return (np.linalg.norm(x, axis=-1) - radius - bump * bumps) / lipschitz

    return sdf


OBJECTS: dict[str, Callable[..., SDF]] = {
    "blob": blob_sdf,
    "torus_knot": torus_knot_sdf,
    "bowl_sphere": bowl_sphere_sdf,
    "csg_statue": csg_statue_sdf,
}


def make_sdf(kind: str, params: dict) -> SDF:
    if kind not in OBJECTS:
        raise SceneSpecError(f"unknown object type {kind!r}; choose one of {', '.join(OBJECTS)}, or mesh "
                             f"(with path = a mesh file)")
    try:
        return OBJECTS[kind](**params)
    except TypeError as e:
        raise SceneSpecError(f"bad parameters for object {kind!r}: {e}") from None


# ---------------------------------------------------------------- meshing
@dataclass
class ObjectMesh:
    """A triangle mesh in the object frame."""

    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64
    normals: np.ndarray  # [V, 3] unit, outward (SDF gradient)


def sdf_gradient(sdf: SDF, p: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """Central-difference gradient of *sdf* at points ``[N, 3]``."""
    g = np.zeros_like(p)
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        g[:, i] = (sdf(p + e) - sdf(p - e)) / (2 * eps)
    return g


def mesh_sdf(sdf: SDF, resolution: int, bound: float = 1.05) -> ObjectMesh:
    """Marching cubes of the zero level set of *sdf* on a ``resolution^3`` grid over
    ``[-bound, bound]^3``, vertex normals from the SDF gradient."""
    from ..geometry.mesh import extract_mesh

    try:
        verts, faces = extract_mesh(sdf, resolution, bound)
    except ValueError as e:
        raise SceneSpecError(f"cannot mesh the object: {e}") from None
    n = sdf_gradient(sdf, verts)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return ObjectMesh(verts.astype(np.float64), faces, n)


MESH_RADIUS = 0.95
"""A mesh object's largest vertex distance from its bounding box's centre, in the object
frame (the built-in objects reach 0.88-0.99 of the unit sphere)."""


def mesh_from_file(path: str | Path, subdivisions: int = 1) -> ObjectMesh:
    """A triangle mesh read from *path* (trimesh) as an object: its holes filled where
    trimesh can, Loop-subdivided *subdivisions* times (a scanned mesh's facets would show in
    the silhouette and the shading), centred on its bounding box and scaled so that its
    farthest vertex lies at :data:`MESH_RADIUS`; smooth outward vertex normals."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise SceneSpecError(f"[object] path = {str(path)!r}: mesh file not found (relative paths are read from "
                             f"the scene file's directory)")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise SceneSpecError(f"[object] path = {str(path)!r}: cannot read the mesh ({e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneSpecError(f"[object] path = {str(path)!r}: no triangles in the file")
    if not isinstance(subdivisions, int) or not 0 <= subdivisions <= 3:
        raise SceneSpecError(f"[object] params.subdivisions = {subdivisions!r}: give an integer from 0 to 3")
    trimesh.repair.fill_holes(mesh)
    trimesh.repair.fix_normals(mesh)
    if subdivisions:
        mesh = mesh.subdivide_loop(iterations=subdivisions)
    v = np.asarray(mesh.vertices, np.float64)
    v = v - (v.min(0) + v.max(0)) / 2
    v *= MESH_RADIUS / max(float(np.linalg.norm(v, axis=-1).max()), 1e-12)
    mesh = trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)
    n = np.asarray(mesh.vertex_normals, np.float64)
    return ObjectMesh(v, np.asarray(mesh.faces, np.int64), n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12))


@lru_cache(maxsize=8)
def _cached_mesh(kind: str, params_key: tuple, resolution: int, path: str = "", mtime: float = 0.0) -> ObjectMesh:
    if kind == "mesh":
        try:
            return mesh_from_file(path, **dict(params_key))
        except TypeError as e:
            raise SceneSpecError(f"bad parameters for object 'mesh': {e}") from None
    return mesh_sdf(make_sdf(kind, dict(params_key)), resolution)


def build_object_mesh(kind: str, params: dict, resolution: int, path: str = "") -> ObjectMesh:
    """Mesh of a built-in object, or of ``kind = "mesh"`` the mesh file *path* (cached per
    process: tests synthesise the same object often)."""
    if kind == "mesh" and not path:
        raise SceneSpecError("[object] type = 'mesh' needs path = the mesh file (OBJ, PLY, ...)")
    key = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in params.items()))
    mtime = Path(path).stat().st_mtime if kind == "mesh" and Path(path).is_file() else 0.0
    return _cached_mesh(kind, key, resolution, path if kind == "mesh" else "", mtime)


def spherical_uv_mesh(mesh: ObjectMesh) -> tuple[ObjectMesh, np.ndarray]:
    """UVs from azimuth around +y and polar angle, with vertices split along the seam so no
    triangle wraps around; returns (mesh with duplicated seam vertices, uv ``[V', 2]``).
    Gives a tangent (dp/du) along the azimuth: circular "brushing" around the vertical axis."""
    v = mesh.vertices
    u = (np.arctan2(v[:, 0], -v[:, 2]) / (2 * np.pi)) % 1.0
    r = np.maximum(np.linalg.norm(v, axis=-1), 1e-9)
    w = np.arccos(np.clip(v[:, 1] / r, -1, 1)) / np.pi
    faces = mesh.faces.copy()
    fu = u[faces]
    wraps = (fu.max(axis=1) - fu.min(axis=1)) > 0.5
    verts, normals, uv = [v], [mesh.normals], [np.stack([u, w], -1)]
    if np.any(wraps):
        sub = faces[wraps]
        low = u[sub] < 0.5
        idx = np.unique(sub[low])
        remap = np.full(len(v), -1, np.int64)
        remap[idx] = len(v) + np.arange(len(idx))
        verts.append(v[idx])
        normals.append(mesh.normals[idx])
        uv.append(np.stack([u[idx] + 1.0, w[idx]], -1))
        sub = np.where(low, remap[sub], sub)
        faces[wraps] = sub
    out = ObjectMesh(np.concatenate(verts), faces, np.concatenate(normals))
    return out, np.concatenate(uv).astype(np.float64)


# ---------------------------------------------------------------- material fields
def pattern_field(p: np.ndarray, pattern: dict) -> np.ndarray:
    """Scalar field in [0, 1] at object-frame points ``[N, 3]`` from a pattern spec:
    ``{"type": "stripes", "axis": [0,1,0], "frequency": 3}``, ``{"type": "checker", "frequency": 2,
    "softness": 0.15}``, ``{"type": "waves", "frequency": 2, "seed": 1}`` or ``{"type": "constant"}``."""
    kind = pattern.get("type", "constant")
    f = float(pattern.get("frequency", 2.0))
    if kind == "constant":
        return np.zeros(len(p))
    if kind == "stripes":
        a = np.asarray(pattern.get("axis", [0.0, 1.0, 0.0]), np.float64)
        a = a / np.linalg.norm(a)
        return 0.5 + 0.5 * np.sin(2 * np.pi * f * (p @ a))
    if kind == "checker":
        s = float(pattern.get("softness", 0.15))
        c = np.prod(np.sin(np.pi * f * p + 0.3), axis=-1)
        return 0.5 + 0.5 * np.tanh(c / s)
    if kind == "waves":
        rng = np.random.default_rng(int(pattern.get("seed", 0)))
        dirs = rng.normal(size=(4, 3))
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        phases = rng.uniform(0, 2 * np.pi, 4)
        val = np.mean(np.sin(2 * np.pi * f * (p @ dirs.T) + phases), axis=-1)
        return np.clip(0.5 + 0.9 * val, 0.0, 1.0)
    raise SceneSpecError(f"unknown pattern type {kind!r}; choose constant, stripes, checker or waves")


def material_at(p_obj: np.ndarray, material) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(albedo ``[N, 3]``, roughness ``[N]``, metallic ``[N]``) of a MaterialSpec at object points."""
    t_a = pattern_field(p_obj, material.albedo_pattern)[:, None]
    albedo = (1 - t_a) * np.asarray(material.albedo_a) + t_a * np.asarray(material.albedo_b)
    t_r = pattern_field(p_obj, material.roughness_pattern)
    roughness = (1 - t_r) * material.roughness_a + t_r * material.roughness_b
    metallic = np.full(len(p_obj), float(material.metallic))
    return albedo, roughness, metallic
