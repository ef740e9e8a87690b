"""Synthetic captures: layout, ground truth and the camera convention, checked geometrically."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.ndimage import binary_dilation

from invrender.data.image_io import read_exr, read_exr_channels


def test_layout_and_ground_truth(knot_capture):
    d = knot_capture
    for sub in ["image", "mask", "image_hdr", "gt/albedo", "gt/roughness", "gt/metallic", "gt/normal",
                "gt/depth", "gt/effect"]:
        files = sorted((d / sub).iterdir())
        assert [f.stem for f in files] == [f"{i:04d}" for i in range(8)], sub
    cams = np.load(d / "cameras.npz")
    assert sorted(cams.files) == sorted([f"world_mat_{i}" for i in range(8)] + [f"scale_mat_{i}" for i in range(8)])
    meta = json.loads((d / "gt" / "scene.json").read_text())
    assert meta["views"] == 8 and meta["resolution"] == 32 and meta["effects"] == {}
    assert (d / "gt" / "envmap.exr").exists() and (d / "gt" / "mesh.ply").exists()
    # no temporary directory left behind
    assert not [p for p in d.parent.iterdir() if p.name.startswith(".")]

    # ground-truth maps are consistent with the mask and physically ranged
    from invrender.data.image_io import read_mask

    mask, _ = read_mask(d / "mask" / "0000.png")
    albedo = read_exr(d / "gt" / "albedo" / "0000.exr")
    rough = read_exr_channels(d / "gt" / "roughness" / "0000.exr")["Y"]
    normal = read_exr(d / "gt" / "normal" / "0000.exr")
    depth = read_exr_channels(d / "gt" / "depth" / "0000.exr")["Z"]
    spec = meta["scene"]["material"]
    lo = np.minimum(spec["albedo_a"], spec["albedo_b"]) - 1e-3
    hi = np.maximum(spec["albedo_a"], spec["albedo_b"]) + 1e-3
    assert np.all((albedo[mask] >= lo) & (albedo[mask] <= hi))
    assert np.all((rough[mask] >= spec["roughness_a"] - 1e-3) & (rough[mask] <= spec["roughness_b"] + 1e-3))
    assert np.allclose(np.linalg.norm(normal[mask], axis=-1), 1.0, atol=1e-3)
    # depth lies within the bounding sphere's depth range
    c2w = np.array(meta["c2w_true"][0])
    bc, br = np.array(meta["bounding_sphere"]["center"]), meta["bounding_sphere"]["radius"]
    zc = (bc - c2w[:3, 3]) @ c2w[:3, 2]
    assert np.all((depth[mask] > zc - br) & (depth[mask] < zc + br))
    # normals face the camera
    view_dir = c2w[:3, 2]
    assert np.mean(normal[mask] @ view_dir < 0.05) > 0.98


def test_mesh_projects_inside_masks(knot_capture):
    """GT mesh vertices (world) projected through the *loaded* cameras land inside the masks.

    Vertices on the silhouette sit on pixels of about half coverage, so "inside" allows one
    pixel (the mask dilated once); a half-pixel convention error would still show as a drop in
    the strict count relative to half-pixel shifted projections, which is checked too."""
    from invrender import load_dataset

    vs = load_dataset(knot_capture)
    mesh = trimesh.load(knot_capture / "gt" / "mesh.ply", process=False)
    p_norm = vs.to_normalized(np.asarray(mesh.vertices))
    assert np.linalg.norm(p_norm, axis=-1).max() < 1.0  # object inside the unit sphere
    h, w = vs.resolution
    for v in range(vs.n_views):
        uv, z = vs.project(p_norm, v)
        assert np.all(z > 0)
        col, row = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        assert np.all((col >= 0) & (col < w) & (row >= 0) & (row < h))
        loose = binary_dilation(vs.masks[v])[row, col].mean()
        assert loose >= 0.99, f"view {v}: only {loose:.3f} of vertices inside the mask"
        strict = vs.masks[v][row, col].mean()
        for du, dv in [(0.5, 0), (-0.5, 0), (0, 0.5), (0, -0.5)]:
            c2 = np.clip(np.rint(uv[:, 0] + du).astype(int), 0, w - 1)
            r2 = np.clip(np.rint(uv[:, 1] + dv).astype(int), 0, h - 1)
            assert strict >= vs.masks[v][r2, c2].mean() - 0.01


def test_same_seed_same_capture(tmp_path, knot_capture):
    from conftest import TINY, tiny_spec

    from invrender import synth

    out = tmp_path / "again"
    synth(tiny_spec("knot"), out, quiet=True, **TINY)
    a = read_exr(knot_capture / "image_hdr" / "0003.exr")
    b = read_exr(out / "image_hdr" / "0003.exr")
    assert np.array_equal(a, b)


def test_refuses_to_overwrite(knot_capture):
    from conftest import TINY, tiny_spec

    from invrender import synth
    from invrender.errors import InvRenderError

    with pytest.raises(InvRenderError, match="exists and is not empty"):
        synth(tiny_spec("knot"), knot_capture, quiet=True, **TINY)


def test_never_replaces_the_working_directory_or_a_folder_that_is_not_a_capture(tmp_path, monkeypatch):
    """`synth --out .` rendered, then removed everything in the working directory; and
    --overwrite replaced any non-empty folder. Both are refused before anything renders."""
    from conftest import TINY, tiny_spec

    from invrender import synth
    from invrender.errors import InvRenderError

    work = tmp_path / "work"
    (work / "inner").mkdir(parents=True)
    (work / "notes.txt").write_text("keep me")
    monkeypatch.chdir(work / "inner")
    for out in (".", "..", str(work / "inner")):
        with pytest.raises(InvRenderError, match="holds the current directory"):
            synth(tiny_spec("knot"), out, quiet=True, overwrite=True, **TINY)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InvRenderError, match="not a capture synth wrote"):
        synth(tiny_spec("knot"), work, quiet=True, overwrite=True, **TINY)
    assert (work / "notes.txt").read_text() == "keep me"
    for seeds in ({"seed": -1}, {"seed": 42950}, {"sampler_seed": 10**6}):  # Mitsuba's seeds are 32 bits
        with pytest.raises(InvRenderError, match=r"0 <= seed \(and sampler_seed\) <= 40000"):
            synth(tiny_spec("knot"), tmp_path / "new", quiet=True, **{**TINY, **seeds})


@pytest.mark.parametrize("scene", ["bowl", "statue"])
def test_other_scenes_render(scene, effect_capture):
    d = effect_capture(scene, None)
    img = read_exr(d / "image_hdr" / "0000.exr")
    from invrender.data.image_io import read_mask

    mask, _ = read_mask(d / "mask" / "0000.png")
    assert 0.05 < mask.mean() < 0.9
    assert np.isfinite(img).all() and img[mask].mean() > 0.02
    assert img[~binary_dilation(mask)].max() == 0.0  # black background (emitters hidden)


def test_envmap_light_type(tmp_path):
    """[light] type = "envmap" reads an EXR (relative to the scene file), resampled to width."""
    from invrender.data.image_io import write_exr
    from invrender.errors import InvRenderError
    from invrender.synthetic.capture import environment_map
    from invrender.synthetic.spec import load_scene_spec

    env = np.zeros((16, 32, 3), np.float32)
    env[:8] = [1.0, 0.5, 0.25]  # bright sky, dark ground
    write_exr(tmp_path / "sky.exr", env)
    (tmp_path / "s.toml").write_text('[object]\ntype = "blob"\n[light]\ntype = "envmap"\npath = "sky.exr"\nwidth = 64\n')
    spec = load_scene_spec(tmp_path / "s.toml")
    out = environment_map(spec)
    assert out.shape == (32, 64, 3)
    assert np.allclose(out[2, 10], [1.0, 0.5, 0.25], atol=1e-5) and np.allclose(out[-2, 10], 0.0, atol=1e-5)
    spec.light.path = str(tmp_path / "missing.exr")
    with pytest.raises(InvRenderError, match="no such file"):
        environment_map(spec)


def test_a_room_far_away_is_the_environment_map_and_a_near_one_shows_parallax(tmp_path):
    """``[light] room_radius``: the map painted inside a sphere. Seen from the sphere's centre
    it is the Mitsuba envmap (same orientation, same radiance); a capture in a room 4
    bounding radii across lights the object otherwise than the map at infinity; a room inside
    the camera orbit is refused."""
    import dataclasses

    from conftest import TINY, tiny_spec

    from invrender import synth
    from invrender.errors import InvRenderError
    from invrender.synthetic.capture import environment_emitter, environment_map
    from invrender.variant import set_variant

    mi = set_variant()
    spec = tiny_spec("knot", views=2)
    env = environment_map(spec).astype(np.float32)

    def look(emitter, d):
        up = [0, 1, 0] if abs(d[1]) < 0.9 else [1, 0, 0]
        sensor = {"type": "perspective", "fov": 60, "to_world": mi.ScalarTransform4f().look_at(
            origin=[0, 0, 0], target=d, up=up), "film": {"type": "hdrfilm", "width": 16, "height": 16,
                                                          "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 16}}
        scene = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 1}, "sensor": sensor,
                              "env": emitter})
        return np.array(mi.render(scene, seed=1))[..., :3]

    for d in ([1, 0, 0], [0, 0, 1], [0.3, 0.8, -0.5], [-0.6, -0.5, 0.2]):
        far = look(environment_emitter(mi, env), d)
        room = look(environment_emitter(mi, env, ([0.0, 0.0, 0.0], 50.0)), d)
        assert np.abs(room - far).mean() < 0.02 * far.mean()
        assert np.corrcoef(room.ravel(), far.ravel())[0, 1] > 0.999

    synth(spec, tmp_path / "far", quiet=True, **TINY)
    spec.light = dataclasses.replace(spec.light, room_radius=4.0)
    synth(spec, tmp_path / "room", quiet=True, **TINY)
    meta = json.loads((tmp_path / "room" / "gt" / "scene.json").read_text())
    radius = meta["bounding_sphere"]["radius"]
    assert meta["room"]["radius"] == pytest.approx(4.0 * radius)
    for v in range(2):
        a = read_exr(tmp_path / "far" / "image_hdr" / f"{v:04d}.exr")
        b = read_exr(tmp_path / "room" / "image_hdr" / f"{v:04d}.exr")
        inside = a.mean(-1) > 0
        change = np.abs(a - b)[inside].mean() / a[inside].mean()
        print(f"view {v}: the room at 4 radii changes the photo by {change:.3f} (relative L1)")
        assert 0.05 < change and 0.5 < b[inside].mean() / a[inside].mean() < 2.0
    spec.light = dataclasses.replace(spec.light, room_radius=2.0)
    with pytest.raises(InvRenderError, match="inside the camera orbit"):
        synth(spec, tmp_path / "inside", quiet=True, **TINY)


def test_model_rays_are_the_capture_sensors_rays(knot_capture):
    """The rays the model traces through each pixel centre (the dataset's ``cameras.npz``,
    loaded and normalised, through :class:`CameraRig`) are the rays Mitsuba's perspective
    sensor of the synthesis shoots through it, in direction and origin: no half-pixel,
    field-of-view or axis difference between the captures and the model, anywhere in the
    frame."""
    import drjit as dr

    import invrender  # noqa: F401
    from invrender.camera.pinhole import CameraRig
    from invrender.data import load_dataset
    from invrender.render.scene import MI_TO_CV
    from invrender.synthetic.capture import capture_sensor
    from invrender.variant import jit, set_variant

    mi = set_variant()
    ns = jit()
    meta = json.loads((knot_capture / "gt" / "scene.json").read_text())
    vs = load_dataset(str(knot_capture))
    h, w = vs.resolution
    rig = CameraRig(vs.K, vs.c2w)
    row, col = (a.ravel().astype(np.float32) for a in np.mgrid[0:h, 0:w])
    for view in (0, 5):
        o, d = rig.rays(dr.full(ns.UInt32, view, h * w), ns.Float(col), ns.Float(row))
        d_model = np.array(d).T
        distance = np.linalg.norm(np.array(meta["c2w_true"][view])[:3, 3] - meta["bounding_sphere"]["center"])
        # the synthesis's own sensor, posed at the view's true camera
        sensor = capture_sensor(mi, np.array(meta["intrinsics"]), w, 1, distance)
        sensor["to_world"] = mi.ScalarTransform4f(np.array(meta["c2w_true"][view]) @ MI_TO_CV)
        sensor = mi.load_dict(sensor)
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((col + 0.5) / w, (row + 0.5) / h), mi.Point2f(0.5))
        d_mi = np.array(ray.d).T
        # the angle between unit vectors (|d1 - d2| in radians; arccos is inexact near 0 in
        # float32): a half-pixel shift here is 0.6 degrees
        angle = np.degrees(np.linalg.norm(d_model - d_mi, axis=-1))
        assert angle.max() < 0.005, (view, angle.max())
        # Mitsuba starts its rays at the near clip plane: its origins lie on the model's rays
        gap = np.array(ray.o).T - vs.to_world(np.array(o).T)  # [H W, 3] world units
        off_ray = np.linalg.norm(gap - (gap * d_model).sum(-1, keepdims=True) * d_model, axis=-1)
        assert off_ray.max() < 1e-5 * distance, off_ray.max()


def test_a_mesh_file_is_an_object_centred_and_scaled_into_the_unit_sphere(tmp_path):
    """``[object] type = "mesh"``: a triangle mesh read from a file (relative to the scene
    file), its hole filled, subdivided, centred and scaled to the object frame, rendered with
    its silhouette where its vertices project."""
    from invrender import load_dataset, synth
    from invrender.errors import SceneSpecError
    from invrender.synthetic.objects import MESH_RADIUS, build_object_mesh
    from invrender.synthetic.spec import load_scene_spec

    box = trimesh.creation.box(extents=[2.0, 1.0, 0.5])
    box.apply_translation([5.0, -3.0, 1.0])  # off-centre, not unit-sized
    open_box = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)  # one square face removed
    assert not open_box.is_watertight
    (tmp_path / "meshes").mkdir()
    open_box.export(tmp_path / "meshes" / "box.obj")
    (tmp_path / "s.toml").write_text('[object]\ntype = "mesh"\npath = "meshes/box.obj"\nparams = { subdivisions = 1 }\n'
                                     '[camera]\nviews = 2\nresolution = 24\n[render]\nspp = 8\n')
    spec = load_scene_spec(tmp_path / "s.toml")
    assert spec.object.path == str((tmp_path / "meshes" / "box.obj").resolve())
    m = build_object_mesh(spec.object.type, spec.object.params, spec.object.mesh_resolution, spec.object.path)
    r = np.linalg.norm(m.vertices, axis=-1)
    assert np.isclose(r.max(), MESH_RADIUS) and np.allclose((m.vertices.min(0) + m.vertices.max(0)) / 2, 0, atol=1e-9)
    ext = m.vertices.max(0) - m.vertices.min(0)
    assert np.allclose(ext / ext[0], [1.0, 0.5, 0.25], atol=1e-6)  # the shape is kept, scaled uniformly
    closed = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert closed.is_watertight and len(m.faces) == 4 * 12  # the hole filled (2 triangles), then one Loop step
    assert np.mean(np.sum(m.normals * m.vertices, -1) > 0) == 1.0  # outward normals
    assert np.allclose(np.linalg.norm(m.normals, axis=-1), 1.0)

    d = tmp_path / "cap"
    synth(spec, d, quiet=True)
    vs = load_dataset(d)
    mesh = trimesh.load(d / "gt" / "mesh.ply", process=False)
    p = vs.to_normalized(np.asarray(mesh.vertices))
    for v in range(vs.n_views):
        uv, _ = vs.project(p, v)
        col, row = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        assert binary_dilation(vs.masks[v])[row, col].mean() > 0.99
        assert 0.02 < vs.masks[v].mean() < 0.9

    spec.object.path = str(tmp_path / "missing.obj")
    with pytest.raises(SceneSpecError, match="missing.obj.*not found"):
        build_object_mesh("mesh", {}, 96, spec.object.path)
    with pytest.raises(SceneSpecError, match="needs path"):
        build_object_mesh("mesh", {}, 96, "")
    with pytest.raises(SceneSpecError, match="subdivisions"):
        build_object_mesh("mesh", {"subdivisions": 7}, 96, str(tmp_path / "meshes" / "box.obj"))
