"""Mitsuba scene-dict pieces shared by synthesis, rendering and tests."""

from __future__ import annotations

import math
import warnings

import numpy as np

from ..errors import InvRenderError

MI_TO_CV = np.diag([-1.0, -1.0, 1.0, 1.0])
"""Mitsuba camera axes (+x left, +y up, +z forward) -> OpenCV (+x right, +y down, +z forward);
its own inverse, so ``to_world_mitsuba = c2w_opencv @ MI_TO_CV``."""


SQUARE_PIXEL_TOLERANCE_PX = 2.0
"""Mitsuba's ``perspective`` camera has square pixels and no skew. Intrinsics that differ
from that (fx != fy, or a skew) are rendered with the mean focal length and no skew when the
largest displacement this makes inside the image is at most this many pixels (IDR/DTU
``cameras.npz``: fx 2892.3 vs fy 2883.2 at 1600 x 1200, 1.3 px at full size), with a warning
above :data:`SQUARE_PIXEL_WARN_PX`; beyond it they are an error."""
SQUARE_PIXEL_WARN_PX = 0.25


def mitsuba_intrinsics(K: np.ndarray, width: int, height: int, view: str = "") -> dict:
    """Mitsuba ``perspective`` parameters (``fov`` along x in degrees, ``principal_point_offset_x``
    and ``_y``) for OpenCV intrinsics *K* of a *width* x *height* image, pixel centres at
    integer coordinates (the fit's convention, :meth:`invrender.camera.pinhole.Rig.rays`).

    Mitsuba shifts each film sample by the offset before it maps the film to the near plane,
    so the optical axis lands at film position 0.5 - offset (in units of the film size): the
    offset is 0.5 - (c + 0.5) / size, not the other way round. *view* names the camera in
    errors."""
    fx, fy, skew, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 1]), float(K[0, 2]), float(K[1, 2]))
    f = 0.5 * (fx + fy)
    # the largest displacement (pixels) inside the image from using f and no skew
    off_px = max(abs(fx - f) / fx * max(cx + 0.5, width - 0.5 - cx),
                 abs(fy - f) / fy * max(cy + 0.5, height - 0.5 - cy)) \
        + abs(skew) / fy * max(cy + 0.5, height - 0.5 - cy)
    if off_px > SQUARE_PIXEL_WARN_PX:
        what = (f"camera{' ' + view if view else ''}: fx = {fx:.6g}, fy = {fy:.6g}, skew = {skew:.3g} "
                f"({width} x {height} px)")
        if off_px > SQUARE_PIXEL_TOLERANCE_PX:
            raise InvRenderError(
                f"{what}: Mitsuba's perspective camera has square pixels and no skew, and rendering this "
                f"camera with one focal length would move pixels by up to {off_px:.2f} px (more than "
                f"{SQUARE_PIXEL_TOLERANCE_PX:g}); resample the images to square pixels (scale one axis by "
                f"fx / fy) and update the intrinsics, or use a coarser --downscale")
        warnings.warn(f"{what}: rendered by Mitsuba with the mean focal length {f:.6g} and no skew, "
                      f"which moves pixels by up to {off_px:.2f} px at the image border")
    return {"fov": math.degrees(2.0 * math.atan(0.5 * width / f)), "fov_axis": "x",
            "principal_point_offset_x": 0.5 - (cx + 0.5) / width,
            "principal_point_offset_y": 0.5 - (cy + 0.5) / height}


def perspective_sensor(mi, K: np.ndarray, c2w_world: np.ndarray, width: int, height: int, spp: int = 16,
                       rfilter: str = "box", view: str = "") -> dict:
    """A Mitsuba ``perspective`` sensor dict for OpenCV intrinsics *K* (see
    :func:`mitsuba_intrinsics`) and camera-to-world *c2w_world* (OpenCV axes, dataset world
    coordinates); *view* names the camera in errors."""
    return {
        "type": "perspective", **mitsuba_intrinsics(K, width, height, view),
        "to_world": mi.ScalarTransform4f(np.asarray(c2w_world, np.float64) @ MI_TO_CV),
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": rfilter},
                 "pixel_format": "rgba"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


UP_AXES = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
           "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0)}
"""The world up directions an environment map can be given by name (``--up``)."""
UP_SNAP_DEG = 15.0
"""An up direction estimated from the cameras within this angle of a world axis is that axis."""
UP_MIN_AGREEMENT = 0.5
"""The cameras' mean up vector must be at least this long (1: every camera held alike) for
``auto`` to trust it; below, the cameras have no common up and ``auto`` takes +y."""


def world_up(spec: str, c2w: np.ndarray) -> tuple[np.ndarray, str]:
    """(unit up vector in world coordinates, how it was chosen) for *spec*: one of
    :data:`UP_AXES`, or ``auto``: the cameras' mean up direction (-y of each OpenCV camera
    *c2w* ``[n, 4, 4]``), snapped to the nearest world axis within :data:`UP_SNAP_DEG`. The
    built-in scenes are +y up; a real capture keeps its structure-from-motion frame, whose
    up is anywhere (the `ethiopian_head` capture's cameras hold -y up, 21 degrees off)."""
    if spec in UP_AXES:
        return np.array(UP_AXES[spec]), spec
    if spec != "auto":
        raise InvRenderError(f"--up {spec}: use auto or one of {', '.join(UP_AXES)}")
    mean = -np.asarray(c2w, np.float64)[:, :3, 1].mean(0)
    agreement = float(np.linalg.norm(mean))
    if agreement < UP_MIN_AGREEMENT:
        warnings.warn(f"--up auto: the cameras share no up direction (mean up vector of length {agreement:.2f}); "
                      f"taking +y, pass --up to choose another")
        return np.array(UP_AXES["+y"]), "+y (the cameras share no up direction)"
    up = mean / agreement
    name, axis = max(UP_AXES.items(), key=lambda kv: float(np.dot(kv[1], up)))
    off_deg = math.degrees(math.acos(min(1.0, float(np.dot(axis, up)))))
    if off_deg <= UP_SNAP_DEG:
        return np.array(axis), f"{name} (the cameras' up, {off_deg:.0f} deg off)"
    return up, f"the cameras' mean up ({', '.join(f'{x:.3f}' for x in up)}; nearest axis {name}, {off_deg:.0f} deg off)"


def envmap_to_world(up: np.ndarray, rotate_deg: float = 0.0) -> np.ndarray:
    """``[4, 4]`` to_world of a Mitsuba ``envmap`` (whose map has +y up) that puts the map's
    up along *up* (unit, world coordinates), turned by *rotate_deg* about it."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    # the least turn from the map's +y to up; for an up in the lower half, a half turn about +x
    # first (+y to -y) and then the least turn from -y, so that the map's azimuth does not flip
    # between ups just off -y (a structure-from-motion frame's usual up)
    flip = np.eye(3) if up[1] >= 0 else np.diag([1.0, -1.0, -1.0])
    y = flip @ np.array([0.0, 1.0, 0.0])
    axis, c = np.cross(y, up), float(np.dot(y, up))
    s = float(np.linalg.norm(axis))
    if s < 1e-9:
        least = np.eye(3)
    else:
        k = axis / s
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        least = np.eye(3) + s * kx + (1.0 - c) * kx @ kx
    align = least @ flip
    t = math.radians(rotate_deg)
    turn = np.array([[math.cos(t), 0.0, math.sin(t)], [0.0, 1.0, 0.0], [-math.sin(t), 0.0, math.cos(t)]])
    out = np.eye(4)
    out[:3, :3] = align @ turn
    return out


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
