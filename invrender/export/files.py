"""``invrender export``: the fitted asset as files other tools read.

- ``ply``: the mesh with per-vertex normals, sRGB vertex colours (albedo) and float vertex
  properties ``albedo_r/g/b`` (linear), ``roughness``, ``metallic``.
- ``obj``: mesh with UVs (xatlas) + ``.mtl`` with baked textures (``map_Kd`` albedo, and the
  PBR extension's ``map_Pr`` roughness / ``map_Pm`` metallic).
- ``glb``: glTF 2.0 binary with a metallic-roughness material (base colour texture in sRGB,
  metallicRoughness texture with roughness in G and metallic in B, as the spec says), which
  Blender's importer reads.
- ``mitsuba``: a directory with ``scene.xml`` (principled BSDF on bitmap textures, the
  fitted light as an ``envmap`` EXR, a camera of the fitted dataset), ``mesh.ply`` and the
  EXR textures; ``mitsuba.load_file`` renders it unchanged.

Textures are baked in UV space: the UV layout is ray cast by Mitsuba as a flat mesh, which
gives each texel its triangle and barycentric coordinates; the SVBRDF network is queried at
the corresponding surface points, and the texels outside the charts are filled from the
nearest chart texel (no seams under bilinear filtering).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import write_json
from ..errors import InvRenderError
from ..variant import jit
from .asset import BakedAsset

FORMATS = ("ply", "obj", "glb", "mitsuba")


@dataclass
class TexturedAsset:
    """A UV-unwrapped mesh with baked textures (numpy; world coordinates)."""

    vertices: np.ndarray
    """``[V', 3]`` world positions (vertices split along UV seams)."""
    faces: np.ndarray
    """``[F, 3]``."""
    normals: np.ndarray
    """``[V', 3]``."""
    uv: np.ndarray
    """``[V', 2]`` in [0, 1], v up (OBJ / glTF / Mitsuba flip it as each expects, see writers)."""
    albedo: np.ndarray
    """``[S, S, 3]`` linear base colour, row 0 at v = 1."""
    roughness: np.ndarray
    """``[S, S]``."""
    metallic: np.ndarray
    """``[S, S]``."""
    specular: float = 0.5


MIN_TEXTURE_SIZE, MAX_TEXTURE_SIZE = 16, 8192
"""The texture sizes :func:`unwrap_and_bake` accepts (texels per side). The bake holds about
175 bytes per texel at its peak (0.76 GB at 1024, 1.3 GB at 2048; about 12 GB at 8192)."""


FORMAT_SUFFIX = {"ply": ".ply", "obj": ".obj", "glb": ".glb"}
"""The file name ending each single-file format is read by (``mitsuba`` writes a folder)."""


def check_out_path(out: Path, directory: bool, suffix: str | None = None) -> None:
    """An :class:`InvRenderError` naming ``--out`` unless *out* can be written: a file (not an
    existing folder) ending in *suffix*, or with *directory* a folder (not an existing file).
    Checked before the bake, which takes minutes."""
    if directory and out.exists() and not out.is_dir():
        raise InvRenderError(f"--out {out}: is a file; give a folder (it is made if missing)")
    if not directory and out.is_dir():
        name = f"{out.name or 'out'}{suffix or ''}"
        raise InvRenderError(f"--out {out}: is a folder; give a file name, e.g. {out / name}")
    if suffix and out.suffix.lower() != suffix:
        raise InvRenderError(f"--out {out}: this format's files end in {suffix}; name it {out.with_suffix(suffix)}")


def check_texture_size(size: int) -> None:
    """An :class:`InvRenderError` naming ``--texture-size`` unless *size* is one that
    :func:`unwrap_and_bake` can bake."""
    if not MIN_TEXTURE_SIZE <= int(size) <= MAX_TEXTURE_SIZE:
        raise InvRenderError(f"texture size {size} (--texture-size): use {MIN_TEXTURE_SIZE} to {MAX_TEXTURE_SIZE} "
                             f"texels a side (default 1024)")


def unwrap_and_bake(asset: BakedAsset, model, phys, vs, size: int = 1024) -> TexturedAsset:
    """UV-unwrap *asset* with xatlas and bake the SVBRDF of *phys* into ``size^2`` textures."""
    import drjit as dr
    import mitsuba as mi
    import xatlas
    from scipy import ndimage

    check_texture_size(size)
    ns = jit()
    vmap, faces, uv = xatlas.parametrize(asset.vertices.astype(np.float32), asset.faces.astype(np.uint32))
    verts = asset.vertices[vmap]
    normals = asset.normals[vmap]
    # the UV layout as a flat mesh, ray cast from +z at every texel centre
    flat = np.concatenate([uv, np.zeros((len(uv), 1))], 1).astype(np.float32)
    props = mi.Properties()
    mesh = mi.Mesh("uv_layout", len(flat), len(faces), props=props)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(flat.ravel())
    params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
    params.update()
    scene = mi.load_dict({"type": "scene", "layout": mesh})
    j, i = np.meshgrid(np.arange(size), np.arange(size))  # i: row, j: column
    u = (j.ravel() + 0.5) / size
    v = 1.0 - (i.ravel() + 0.5) / size
    ray = mi.Ray3f(mi.Point3f(u.astype(np.float32), v.astype(np.float32), np.full(u.shape, 1.0, np.float32)),
                   mi.Vector3f(0, 0, -1))
    pi = scene.ray_intersect_preliminary(ray)
    valid = np.array(pi.is_valid(), bool)
    prim = np.array(pi.prim_index, np.int64)[valid]
    b = np.array(pi.prim_uv, np.float64).T[valid]  # barycentrics of vertices 1 and 2
    tri = faces[prim]
    w0 = 1.0 - b[:, 0] - b[:, 1]
    p_world = w0[:, None] * verts[tri[:, 0]] + b[:, :1] * verts[tri[:, 1]] + b[:, 1:2] * verts[tri[:, 2]]
    p_norm = vs.to_normalized(p_world)
    n_t = len(p_norm)
    alb = np.zeros((n_t, 3), np.float32)
    rough = np.zeros(n_t, np.float32)
    metal = np.zeros(n_t, np.float32)
    chunk = 1 << 16
    with dr.suspend_grad():
        for s in range(0, n_t, chunk):
            x = ns.Array3f(p_norm[s:s + chunk].T.astype(np.float32))
            p = phys.svbrdf(x, model.sdf(x, with_gradient=False, with_feature=True).feature)
            alb[s:s + chunk] = np.array(p.base_color).T
            rough[s:s + chunk] = np.array(p.roughness)
            metal[s:s + chunk] = np.array(p.metallic)
    tex = np.zeros((size * size, 5), np.float32)
    tex[valid] = np.concatenate([alb, rough[:, None], metal[:, None]], 1)
    covered = valid.reshape(size, size)
    if covered.any() and not covered.all():  # fill the gutters from the nearest chart texel
        _, (ii, jj) = ndimage.distance_transform_edt(~covered, return_indices=True)
        tex = tex.reshape(size, size, 5)[ii, jj].reshape(-1, 5)
    tex = tex.reshape(size, size, 5)
    return TexturedAsset(verts, faces.astype(np.int64), normals, uv.astype(np.float64), tex[..., :3],
                         tex[..., 3], tex[..., 4], asset.specular)


def _srgb_u8(x: np.ndarray) -> np.ndarray:
    from ..data.image_io import linear_to_srgb

    return (np.clip(linear_to_srgb(x), 0, 1) * 255 + 0.5).astype(np.uint8)


def _u8(x: np.ndarray) -> np.ndarray:
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)


def write_ply(asset: BakedAsset, path: Path) -> None:
    import trimesh

    mesh = trimesh.Trimesh(asset.vertices, asset.faces, vertex_normals=asset.normals, process=False)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.concatenate(
        [_srgb_u8(asset.albedo), np.full((len(asset.albedo), 1), 255, np.uint8)], 1))
    for c, name in enumerate("rgb"):
        mesh.vertex_attributes[f"albedo_{name}"] = asset.albedo[:, c].astype(np.float32)
    mesh.vertex_attributes["roughness"] = asset.roughness.astype(np.float32)
    mesh.vertex_attributes["metallic"] = asset.metallic.astype(np.float32)
    path.write_bytes(mesh.export(file_type="ply"))


def write_obj(t: TexturedAsset, path: Path) -> list[Path]:
    from PIL import Image

    # mtllib and map_* name files without quoting: the names written beside the OBJ have no spaces
    stem = path.parent / path.stem.replace(" ", "_")
    files = {"albedo": Path(f"{stem}_albedo.png"), "roughness": Path(f"{stem}_roughness.png"),
             "metallic": Path(f"{stem}_metallic.png")}
    Image.fromarray(_srgb_u8(t.albedo)).save(files["albedo"])
    Image.fromarray(_u8(t.roughness)).save(files["roughness"])
    Image.fromarray(_u8(t.metallic)).save(files["metallic"])
    mtl = Path(f"{stem}.mtl")
    # Ks: the dielectric specular level (Blender's importer reads its mean as the Principled
    # BSDF's "Specular IOR Level", 0.5 = 4 % reflectance); Pr and Pm scale the PBR maps
    ks = f"{t.specular:.4f}"
    mtl.write_text("# invrender: baked SVBRDF (PBR extension: Pr roughness, Pm metallic; linear maps)\n"
                   f"newmtl invrender\nKd 1 1 1\nKs {ks} {ks} {ks}\nPr 1\nPm 1\n"
                   f"map_Kd {files['albedo'].name}\nmap_Pr {files['roughness'].name}\nmap_Pm {files['metallic'].name}\n")
    lines = [f"mtllib {mtl.name}", "o invrender"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in t.vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in t.uv]
    lines += [f"vn {x:.5f} {y:.5f} {z:.5f}" for x, y, z in t.normals]
    lines.append("usemtl invrender")
    lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in t.faces + 1]
    path.write_text("\n".join(lines) + "\n")
    return [path, mtl, *files.values()]


def write_glb(t: TexturedAsset, path: Path) -> None:
    import trimesh
    from PIL import Image

    mr = np.zeros(t.albedo.shape, np.uint8)
    mr[..., 1] = _u8(t.roughness)  # glTF: roughness in G, metallic in B
    mr[..., 2] = _u8(t.metallic)
    material = trimesh.visual.material.PBRMaterial(
        name="invrender", baseColorTexture=Image.fromarray(_srgb_u8(t.albedo)),
        metallicRoughnessTexture=Image.fromarray(mr), metallicFactor=1.0, roughnessFactor=1.0)
    # glTF's texture origin is the top-left corner; trimesh flips v on export
    mesh = trimesh.Trimesh(t.vertices, t.faces, vertex_normals=t.normals, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=t.uv, material=material))
    path.write_bytes(mesh.export(file_type="glb"))


def write_mitsuba(t: TexturedAsset, light_exr: Path | None, out_dir: Path, camera: dict | None) -> Path:
    """``out_dir/scene.xml`` + ``mesh.ply`` (with UVs) + EXR textures (+ ``envmap.exr``)."""
    import trimesh

    from ..data.image_io import write_exr

    out_dir.mkdir(parents=True, exist_ok=True)
    # Mitsuba looks bitmaps up with v pointing down the image (row 0 at v = 0) and does not
    # flip PLY texture coordinates on load (its OBJ loader does): store 1 - v
    uv_mi = np.stack([t.uv[:, 0], 1.0 - t.uv[:, 1]], 1)
    mesh = trimesh.Trimesh(t.vertices, t.faces, vertex_normals=t.normals, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv_mi))
    (out_dir / "mesh.ply").write_bytes(mesh.export(file_type="ply"))
    write_exr(out_dir / "albedo.exr", t.albedo)
    write_exr(out_dir / "roughness.exr", t.roughness)
    write_exr(out_dir / "metallic.exr", t.metallic)
    env = ""
    if light_exr is not None:
        (out_dir / "envmap.exr").write_bytes(Path(light_exr).read_bytes())
        env = '    <emitter type="envmap">\n        <string name="filename" value="envmap.exr"/>\n    </emitter>\n'
    sensor = ""
    if camera is not None:
        m = " ".join(f"{v:.9g}" for v in np.asarray(camera["to_world"]).ravel())
        sensor = (f'    <sensor type="perspective">\n        <float name="fov" value="{camera["fov"]:.6f}"/>\n'
                  f'        <string name="fov_axis" value="x"/>\n'
                  f'        <float name="principal_point_offset_x" value="{camera["ppx"]:.9g}"/>\n'
                  f'        <float name="principal_point_offset_y" value="{camera["ppy"]:.9g}"/>\n'
                  f'        <transform name="to_world">\n            <matrix value="{m}"/>\n        </transform>\n'
                  f'        <film type="hdrfilm">\n            <integer name="width" value="{camera["width"]}"/>\n'
                  f'            <integer name="height" value="{camera["height"]}"/>\n'
                  f'            <rfilter type="box"/>\n        </film>\n'
                  f'        <sampler type="independent">\n            <integer name="sample_count" value="64"/>\n'
                  f'        </sampler>\n    </sensor>\n')

    def bitmap(name, raw):
        return (f'            <texture type="bitmap" name="{name}">\n'
                f'                <string name="filename" value="{name if name != "base_color" else "albedo"}.exr"/>\n'
                f'                <boolean name="raw" value="{str(raw).lower()}"/>\n            </texture>\n')

    xml = ('<?xml version="1.0" encoding="utf-8"?>\n<!-- invrender export: the fitted object, its baked SVBRDF '
           'and the fitted light -->\n<scene version="3.0.0">\n'
           '    <integrator type="path">\n        <integer name="max_depth" value="8"/>\n'
           '        <boolean name="hide_emitters" value="true"/>  <!-- as invrender relight; false shows the sky -->\n'
           '    </integrator>\n'
           + sensor + env +
           '    <shape type="ply">\n        <string name="filename" value="mesh.ply"/>\n'
           '        <bsdf type="principled">\n'
           + bitmap("base_color", True)
           + bitmap("roughness", True) + bitmap("metallic", True) +
           f'            <float name="specular" value="{t.specular:.4f}"/>\n'
           '        </bsdf>\n    </shape>\n</scene>\n')
    path = out_dir / "scene.xml"
    path.write_text(xml)
    return path


UPRIGHT_FORMATS = ("obj", "glb")
"""Formats for other tools (glTF is +Y up; Blender's OBJ import takes +Y up): written turned so
that the world's up (``up``) is +Y. ``ply`` (for comparison with the dataset, e.g. DTU's
evaluation) and ``mitsuba`` (whose camera and light are the dataset's) keep the dataset frame."""


def upright_rotation(up: np.ndarray) -> np.ndarray:
    """``[3, 3]`` the rotation that turns the unit world direction *up* to +Y (the inverse of
    :func:`invrender.render.scene.envmap_to_world`'s turn, without its spin)."""
    from ..render.scene import envmap_to_world

    return envmap_to_world(up)[:3, :3].T


def export(run: str | Path, fmt: str, out: str | Path, texture_size: int = 1024, mesh_resolution: int = 256,
           up: str = "auto") -> dict:
    """Export the fitted asset of *run* as *fmt* (one of :data:`FORMATS`) to *out*; ``obj`` and
    ``glb`` turned so that the world's *up* (``auto``: the cameras' up, see
    :func:`invrender.render.scene.world_up`; or an axis like ``+y``) is +Y."""
    import dataclasses

    from ..render.scene import MI_TO_CV, UP_AXES, mitsuba_intrinsics, world_c2w, world_up
    from .asset import bake_asset, load_fitted

    if fmt not in FORMATS:
        raise InvRenderError(f"--format {fmt}: choose one of {', '.join(FORMATS)}")
    if up != "auto" and up not in UP_AXES:
        raise InvRenderError(f"--up {up}: use auto or one of {', '.join(UP_AXES)}")
    if up != "auto" and fmt not in UPRIGHT_FORMATS:
        warnings.warn(f"--up {up} is ignored for --format {fmt}: it keeps the dataset frame (only "
                      f"{' and '.join(UPRIGHT_FORMATS)} are turned upright)")
    if fmt != "ply":
        check_texture_size(texture_size)  # before the bake, not after it
    out = Path(out)
    check_out_path(out, directory=fmt == "mitsuba", suffix=FORMAT_SUFFIX.get(fmt))
    cfg, model, phys, vs = load_fitted(run)
    if fmt in UPRIGHT_FORMATS:
        up_world, up_how = world_up(up, vs.c2w)
    if fmt == "mitsuba":  # a camera Mitsuba cannot take fails before the bake, not after it
        h, w = vs.resolution
        intr = mitsuba_intrinsics(vs.K[0], w, h, view=vs.view_name(0))
    asset = bake_asset(model, phys, vs, mesh_resolution)
    info = {"run": str(run), "format": fmt, "vertices": int(len(asset.vertices)), "faces": int(len(asset.faces))}
    if fmt == "ply":
        out.parent.mkdir(parents=True, exist_ok=True)
        write_ply(asset, out)
        info["files"] = [str(out)]
        return _record(run, fmt, info)
    tex = unwrap_and_bake(asset, model, phys, vs, texture_size)
    # the UV seams split vertices: count the ones written
    info.update(vertices=int(len(tex.vertices)), mesh_vertices=int(len(asset.vertices)), texture_size=texture_size)
    if fmt in UPRIGHT_FORMATS:
        turn = upright_rotation(up_world)
        tex = dataclasses.replace(tex, vertices=tex.vertices @ turn.T, normals=tex.normals @ turn.T)
        info["up"] = {"world": [round(float(x), 6) for x in up_world], "chosen": up_how,
                      "to_dataset_frame": turn.T.round(9).tolist()}  # x_dataset = M x_file
    if fmt == "obj":
        out.parent.mkdir(parents=True, exist_ok=True)
        info["files"] = [str(p) for p in write_obj(tex, out)]
    elif fmt == "glb":
        out.parent.mkdir(parents=True, exist_ok=True)
        write_glb(tex, out)
        info["files"] = [str(out)]
    else:
        cam = {"to_world": world_c2w(vs, 0) @ MI_TO_CV, "fov": intr["fov"],
               "ppx": intr["principal_point_offset_x"], "ppy": intr["principal_point_offset_y"], "width": w, "height": h}
        light = Path(run) / "envmap.exr"
        path = write_mitsuba(tex, light if light.exists() else None, out, cam)
        written = ["mesh.ply", "albedo.exr", "roughness.exr", "metallic.exr"] + (["envmap.exr"] if light.exists() else [])
        info["files"] = [str(path)] + [str(out / name) for name in written]
    return _record(run, fmt, info)


def _record(run, fmt: str, info: dict) -> dict:
    """Writes *info* (what was exported where) to ``RUN/export-FMT.json`` and returns it."""
    record = Path(run) / f"export-{fmt}.json"
    try:
        write_json(record, info)
    except OSError as e:  # a read-only run: the export itself is done
        warnings.warn(f"{record}: not written ({e.strerror}); the export is complete")
    return info
