"""Mitsuba scene-dict pieces shared by synthesis, rendering and tests."""

from __future__ import annotations

import math

import numpy as np

MI_TO_CV = np.diag([-1.0, -1.0, 1.0, 1.0])
"""Mitsuba camera axes (+x left, +y up, +z forward) -> OpenCV (+x right, +y down, +z forward);
its own inverse, so ``to_world_mitsuba = c2w_opencv @ MI_TO_CV``."""


def perspective_sensor(mi, K: np.ndarray, c2w_world: np.ndarray, width: int, height: int, spp: int = 16,
                       rfilter: str = "box") -> dict:
    """A Mitsuba ``perspective`` sensor dict for OpenCV intrinsics *K* (no skew) and
    camera-to-world *c2w_world* (OpenCV axes, dataset world coordinates)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(fx - fy) > 1e-6 * fx or abs(K[0, 1]) > 1e-9 * fx:
        raise ValueError("perspective_sensor: Mitsuba's perspective camera needs square pixels and no skew")
    fov = math.degrees(2.0 * math.atan(0.5 * width / fx))
    return {
        "type": "perspective", "fov": fov, "fov_axis": "x",
        # principal point offsets in units of the image size (Mitsuba's convention)
        "principal_point_offset_x": float((cx + 0.5) / width - 0.5),
        "principal_point_offset_y": float((cy + 0.5) / height - 0.5),
        "to_world": mi.ScalarTransform4f(np.asarray(c2w_world, np.float64) @ MI_TO_CV),
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": rfilter},
                 "pixel_format": "rgba"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def world_c2w(vs, view: int) -> np.ndarray:
    """Camera-to-world of a ViewSet view in the dataset's world coordinates."""
    out = np.array(vs.c2w[view], np.float64)  # rotation unchanged: scale_mat is scale + shift
    out[:3, 3] = vs.to_world(out[None, :3, 3])[0]
    return out


def principled_attribute_bsdf(specular: float = 0.5, anisotropic: float = 0.0) -> dict:
    """Mitsuba ``principled`` BSDF reading base colour, roughness and metallic from the mesh
    attributes that :func:`attributed_mesh` adds (no sheen, clearcoat, tint or transmission:
    the model of :mod:`invrender.appearance.brdf`)."""
    return {
        "type": "principled",
        "base_color": {"type": "mesh_attribute", "name": "vertex_albedo"},
        "roughness": {"type": "mesh_attribute", "name": "vertex_roughness"},
        "metallic": {"type": "mesh_attribute", "name": "vertex_metallic"},
        "specular": float(specular),
        "anisotropic": float(anisotropic),
        "spec_tint": 0.0, "sheen": 0.0, "clearcoat": 0.0, "spec_trans": 0.0,
    }


def roughness_metallic_aov_bsdf() -> dict:
    """A diffuse BSDF whose reflectance is (roughness, metallic, 0): its ``albedo`` AOV
    renders the two parameters."""
    return {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_rm"}}


def attributed_mesh(mi, name: str, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                    albedo: np.ndarray, roughness: np.ndarray, metallic: np.ndarray, bsdf: dict,
                    interior: dict | None = None, uv: np.ndarray | None = None):
    """A ``mi.Mesh`` with per-vertex normals and BRDF attributes (``vertex_albedo`` [V, 3],
    ``vertex_roughness``, ``vertex_metallic`` [V], ``vertex_rm`` [V, 3]) and *bsdf*."""
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if interior is not None:
        props["interior"] = mi.load_dict(interior)
    mesh = mi.Mesh(name, len(vertices), len(faces), props=props, has_vertex_normals=True,
                   has_vertex_texcoords=uv is not None)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    params["vertex_normals"] = mi.Float(np.asarray(normals, np.float32).ravel())
    if uv is not None:
        params["vertex_texcoords"] = mi.Float(np.asarray(uv, np.float32).ravel())
    params.update()
    roughness = np.asarray(roughness, np.float32).reshape(-1)
    metallic = np.asarray(metallic, np.float32).reshape(-1)
    mesh.add_attribute("vertex_albedo", 3, mi.Float(np.asarray(albedo, np.float32).ravel()))
    mesh.add_attribute("vertex_roughness", 1, mi.Float(roughness))
    mesh.add_attribute("vertex_metallic", 1, mi.Float(metallic))
    rm = np.stack([roughness, metallic, np.zeros_like(metallic)], -1)
    mesh.add_attribute("vertex_rm", 3, mi.Float(rm.ravel()))
    return mesh
