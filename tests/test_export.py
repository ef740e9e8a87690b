"""invrender export: the formats load in the tools they are for, and the Mitsuba scene
renders what relighting renders."""

import json
from pathlib import Path

import numpy as np
import pytest

import invrender  # noqa: F401


def test_export_formats(blob_material_run, tmp_path):
    import trimesh

    from invrender.cli import main
    from invrender.data.image_io import linear_to_srgb, read_exr_channels
    from invrender.metrics import psnr
    from invrender.variant import set_variant

    run, _ = blob_material_run
    small = ["--mesh-resolution", "64", "--texture-size", "128"]
    # PLY: per-vertex material as float properties
    assert main(["export", str(run), "--format", "ply", "--out", str(tmp_path / "a.ply"), *small]) == 0
    header = (tmp_path / "a.ply").read_bytes()[:1000].decode("latin-1")
    for prop in ["roughness", "metallic", "albedo_r", "red"]:
        assert f" {prop}" in header, header
    ply = trimesh.load(tmp_path / "a.ply", process=False)
    assert len(ply.vertices) > 100
    assert json.loads((run / "export-ply.json").read_text())["files"] == [str(tmp_path / "a.ply")]
    # OBJ with textures and the PBR extension
    assert main(["export", str(run), "--format", "obj", "--out", str(tmp_path / "b.obj"), *small]) == 0
    mtl = (tmp_path / "b.mtl").read_text()
    assert "map_Kd b_albedo.png" in mtl and "map_Pr" in mtl and "map_Pm" in mtl
    assert "\nKs 0.5000 0.5000 0.5000\n" in mtl  # the dielectric specular (Blender reads its mean)
    obj = trimesh.load(tmp_path / "b.obj", process=False, force="mesh")
    assert obj.visual.uv is not None and obj.visual.uv.min() >= 0 and obj.visual.uv.max() <= 1
    # glTF binary with a metallic-roughness material
    assert main(["export", str(run), "--format", "glb", "--out", str(tmp_path / "c.glb"), *small]) == 0
    glb = trimesh.load(tmp_path / "c.glb", force="mesh")
    mat = glb.visual.material
    assert mat.baseColorTexture is not None and mat.metallicRoughnessTexture is not None
    # Mitsuba XML: loads unchanged, and renders view 0 like `invrender relight` does
    out = tmp_path / "mi"
    assert main(["export", str(run), "--format", "mitsuba", "--out", str(out), *small]) == 0
    listed = json.loads((run / "export-mitsuba.json").read_text())["files"]
    assert {Path(f).name for f in listed} == {p.name for p in out.iterdir()} and len(listed) == 6
    mi = set_variant()
    scene = mi.load_file(str(out / "scene.xml"))
    img = np.array(mi.render(scene, spp=64, seed=1), np.float32)[..., :3]
    relit = tmp_path / "relit"
    assert main(["relight", str(run), "--envmap", str(run / "envmap.exr"), "--out", str(relit), "--views", "0",
                 "--spp", "64", "--mesh-resolution", "64", "--quiet"]) == 0
    ch = read_exr_channels(relit / "0000.exr")
    ref = np.stack([ch["R"], ch["G"], ch["B"]], -1)
    p = psnr(linear_to_srgb(img), linear_to_srgb(ref))
    print(f"Mitsuba export vs relight, view 0: {p:.1f} dB")
    # measured here 32.0 dB (two 64-spp renders); on the default scene at 128 px 43.8 dB, and
    # 27.4 dB with the texture coordinates v-flipped
    assert p > 28.0
    # the textures land where the vertex attributes were: albedo AOVs agree
    aov = mi.load_dict({"type": "aov", "aovs": "albedo:albedo",
                        "inner": {"type": "path", "max_depth": 1, "hide_emitters": True}})
    a = np.array(mi.render(scene, spp=16, integrator=aov), np.float32)  # R, G, B, albedo (no alpha)
    both = ch["A"] > 0.99  # inside the object, away from the silhouette
    alb_xml = a[..., 3:6][both]
    alb_rel = np.stack([ch["albedo.R"], ch["albedo.G"], ch["albedo.B"]], -1)[both]
    corr = np.mean([np.corrcoef(alb_xml[:, c], alb_rel[:, c])[0, 1] for c in range(3)])
    assert corr > 0.95, corr
    assert json.loads((run / "export-mitsuba.json").read_text())["format"] == "mitsuba"
    assert main(["export", str(run), "--format", "fbx", "--out", str(tmp_path / "x.fbx")]) == 2


def test_transfer_onto_the_same_geometry_is_the_identity(blob_material_run, tmp_path):
    """A's material on A's own geometry renders like A (the projection onto A's surface is
    then nearly the identity); the new run works with relight."""
    from invrender.cli import main
    from invrender.data.image_io import linear_to_srgb, read_exr_channels
    from invrender.metrics import psnr

    run, _ = blob_material_run
    c = tmp_path / "c"
    assert main(["transfer", str(run), str(run), "--out", str(c)]) == 0
    assert (c / "transfer.json").exists() and (c / "checkpoints" / "source-geometry.npz").exists()
    assert json.loads((c / "transfer.json").read_text())["source_stages"] == {"geometry": "complete",
                                                                            "material": "complete"}
    imgs = []
    for r in (run, c):
        out = tmp_path / f"relit-{r.name}"
        assert main(["relight", str(r), "--envmap", str(run / "envmap.exr"), "--out", str(out), "--views", "1",
                     "--spp", "16", "--mesh-resolution", "64", "--quiet"]) == 0
        ch = read_exr_channels(out / "0001.exr")
        imgs.append(np.stack([ch["albedo.R"], ch["albedo.G"], ch["albedo.B"]], -1) * ch["A"][..., None])
    p = psnr(linear_to_srgb(imgs[0]), linear_to_srgb(imgs[1]))
    print(f"transfer onto the same geometry: albedo PSNR {p:.1f} dB")
    assert p > 35.0
    assert main(["transfer", str(c), str(run), "--out", str(tmp_path / "d")]) == 2  # no transfer of a transfer
    assert main(["transfer", str(run), str(run), "--out", str(c)]) == 2  # not empty
    # a refused transfer writes nothing: B without a geometry checkpoint leaves no RUN_C behind
    no_ckpt = tmp_path / "no-ckpt"
    no_ckpt.mkdir()
    (no_ckpt / "config.json").write_text((run / "config.json").read_text())
    assert main(["transfer", str(run), str(no_ckpt), "--out", str(tmp_path / "e")]) == 2
    assert not (tmp_path / "e").exists()


def test_relight_and_export_turn_to_the_worlds_up_and_bad_options_fail_before_the_bake(blob_material_run, tmp_path, capsys):
    """`relight --up` turns the environment's top to the world's up (a sky over the object
    lights its top under +y and its bottom under -y), `export --up` writes that up as +Y, and
    out-of-range numbers are one-line errors naming
    the option (they were a Dr.Jit abort, a floating-point exception and an IndexError)."""
    import trimesh

    from invrender.cli import main
    from invrender.data.image_io import read_exr, read_exr_channels, write_exr

    run, _ = blob_material_run
    sky = np.full((16, 32, 3), 2.0 ** -6, np.float32)
    sky[:8] = 2.0  # Mitsuba's envmap: the top rows are +y
    write_exr(tmp_path / "sky.exr", sky)
    top_minus_bottom = {}
    for up in ("+y", "-y"):
        out = tmp_path / f"relit{up}"
        assert main(["relight", str(run), "--envmap", str(tmp_path / "sky.exr"), "--out", str(out), "--views", "0",
                     "--spp", "16", "--mesh-resolution", "48", "--up", up, "--quiet"]) == 0
        ch = read_exr_channels(out / "0000.exr")
        lum = (ch["R"] + ch["G"] + ch["B"]) / 3
        n_y = ch["normal.Y"]
        inside = ch["A"] > 0.99
        top_minus_bottom[up] = float(lum[inside & (n_y > 0.5)].mean() - lum[inside & (n_y < -0.5)].mean())
        assert json.loads((out / "relight.json").read_text())["up"]["chosen"] == up
    assert top_minus_bottom["+y"] > 0.05 and top_minus_bottom["-y"] < -0.05, top_minus_bottom
    # the same sky as a Radiance .hdr (written by Mitsuba; 2 and 2^-6 are exact in RGBE) lights it the same
    from invrender.variant import set_variant

    set_variant().Bitmap(sky).write(str(tmp_path / "sky.hdr"))
    assert main(["relight", str(run), "--envmap", str(tmp_path / "sky.hdr"), "--out", str(tmp_path / "relit-hdr"),
                 "--views", "0", "--spp", "16", "--mesh-resolution", "48", "--up", "+y", "--quiet"]) == 0
    np.testing.assert_array_equal(read_exr(tmp_path / "relit-hdr" / "0000.exr"), read_exr(tmp_path / "relit+y" / "0000.exr"))
    # the OBJ for other tools is written with the world's up as +Y: a world that is -y up is
    # turned over (half a turn about +x), and export.json says how to go back
    verts = {}
    for up in ("+y", "-y"):
        path = tmp_path / f"up {up}.obj"  # a space: mtllib and map_* name files without quoting
        assert main(["export", str(run), "--format", "obj", "--out", str(path), "--mesh-resolution", "32",
                     "--texture-size", "16", "--up", up]) == 0
        assert path.read_text().startswith(f"mtllib up_{up}.mtl\n")
        assert f"map_Kd up_{up}_albedo.png" in (tmp_path / f"up_{up}.mtl").read_text()
        verts[up] = trimesh.load(path, process=False, force="mesh").vertices
        back = np.array(json.loads((run / "export-obj.json").read_text())["up"]["to_dataset_frame"])
        np.testing.assert_allclose(back, np.eye(3) if up == "+y" else np.diag([1.0, -1.0, -1.0]), atol=1e-9)
    np.testing.assert_allclose(verts["-y"], verts["+y"] * [1.0, -1.0, -1.0], atol=1e-5)
    capsys.readouterr()
    for argv, option in (
            (["export", str(run), "--format", "obj", "--out", str(tmp_path / "x.obj"), "--texture-size", "0"],
             "--texture-size"),
            (["export", str(run), "--format", "ply", "--out", str(tmp_path / "x.ply"), "--mesh-resolution", "1"],
             "--mesh-resolution"),
            (["export", str(run), "--format", "ply", "--out", str(tmp_path / "x.ply"), "--up", "z"], "--up"),
            (["relight", str(run), "--envmap", str(tmp_path / "sky.exr"), "--out", str(tmp_path / "r"), "--spp", "0"],
             "--spp"),
            (["relight", str(run), "--envmap", str(tmp_path / "sky.exr"), "--out", str(tmp_path / "r"), "--up", "up"],
             "--up"),
            (["relight", str(run), "--envmap", str(tmp_path / "sky.exr"), "--out", str(tmp_path / "r"), "--split",
              "tset"], "--split"),
            (["relight", str(run), "--envmap", str(tmp_path / "sky.exr"), "--out", str(tmp_path / "r"), "--split",
              "test"], "is an idr capture"),
            (["export", str(run), "--format", "obj", "--out", str(tmp_path / "x.obj"), "--texture-size", "16384"],
             "--texture-size"),
            # an --out the writer cannot take fails before the bake (it was a traceback after it)
            (["export", str(run), "--format", "glb", "--out", str(tmp_path)], "is a folder"),
            (["export", str(run), "--format", "obj", "--out", str(tmp_path / "x.glb")], "end in .obj"),
            (["export", str(run), "--format", "mitsuba", "--out", str(tmp_path / "sky.exr")], "is a file"),
            (["relight", str(run), "--envmap", str(tmp_path / "sky.exr"), "--out", str(tmp_path / "sky.exr")],
             "is a file")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("invrender: error: ") and option in err, err
    # ply keeps the dataset frame: an --up given for it is said to be ignored, not silently
    from invrender.export.files import export

    with pytest.warns(UserWarning, match=r"--up \+z is ignored for --format ply"):
        export(run, "ply", tmp_path / "z.ply", mesh_resolution=16, up="+z")
