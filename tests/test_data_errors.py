"""Bad datasets raise DatasetError naming the file (or key) and the fix; soft masks warn."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data_fixtures import make_scene, write_idr, write_llff, write_nerf
from invrender.data import load_dataset
from invrender.data.image_io import write_mask, write_png
from invrender.errors import DatasetError


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture
def idr(tmp_path, scene):
    return write_idr(tmp_path / "idr", scene)


def edit_cameras(root, **changes):
    """Rewrite cameras.npz with keys changed (value None removes the key)."""
    cams = dict(np.load(root / "cameras.npz"))
    for k, v in changes.items():
        if v is None:
            cams.pop(k)
        else:
            cams[k] = v
    np.savez(root / "cameras.npz", **cams)


def fails(root, *needles, **kw):
    """Load *root*, expecting a DatasetError whose message contains every needle."""
    with pytest.raises(DatasetError) as e:
        load_dataset(root, **kw)
    msg = str(e.value)
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    return msg


# ---- IDR -----------------------------------------------------------------------------------

def test_camera_without_image(idr):
    (idr / "image" / "0003.png").unlink()
    (idr / "mask" / "0003.png").unlink()
    fails(idr, "world_mat_3", "no image", "cameras.npz")


def test_image_without_camera(idr):
    edit_cameras(idr, world_mat_5=None, scale_mat_5=None)
    fails(idr, "0005.png", "no camera", "world_mat_5")


def test_extra_image(idr, scene):
    write_png(idr / "image" / "0100.png", linear=scene.images[0])
    fails(idr, "0100.png", "no camera")


def test_missing_mask(idr):
    (idr / "mask" / "0002.png").unlink()
    fails(idr, "0002.png", "missing mask")


def test_extra_mask(idr, scene):
    write_mask(idr / "mask" / "0009.png", scene.masks[0])
    fails(idr, "0009.png", "mask", "no image")


def test_missing_mask_folder(idr):
    for p in (idr / "mask").iterdir():
        p.unlink()
    (idr / "mask").rmdir()
    fails(idr, "mask", "missing")


def test_truncated_png(idr):
    p = idr / "image" / "0001.png"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    fails(idr, "0001.png", "truncated")


def test_non_finite_camera(idr):
    M = dict(np.load(idr / "cameras.npz"))["world_mat_2"]
    M[0, 1] = np.nan
    edit_cameras(idr, world_mat_2=M)
    fails(idr, "world_mat_2", "NaN")


def test_singular_camera(idr):
    M = dict(np.load(idr / "cameras.npz"))["world_mat_1"]
    M[2, :3] = M[0, :3]
    edit_cameras(idr, world_mat_1=M)
    fails(idr, "world_mat_1", "singular")


def test_empty_mask(idr, scene):
    write_mask(idr / "mask" / "0004.png", np.zeros(scene.hw, bool))
    fails(idr, "0004.png", "empty")


def test_image_size_differs(idr):
    write_png(idr / "image" / "0002.png", linear=np.zeros((20, 30, 3)))
    fails(idr, "0002.png", "30x20", "same size")


def test_mask_size_differs(idr):
    write_mask(idr / "mask" / "0003.png", np.ones((12, 16), bool))
    fails(idr, "0003.png", "16x12", "resize")


def test_cameras_for_images_of_another_size(idr):
    """Photos halved with the full-size cameras.npz kept: the principal point falls outside
    the images, which loaded with only a soft-mask warning."""
    cams = dict(np.load(idr / "cameras.npz"))
    keys = sorted(k for k in cams if k.startswith("world_mat_"))
    # K for twice the size: the principal point on the image's edge, a warning
    edit_cameras(idr, **{k: cams[k] * np.array([2.0, 2.0, 1.0, 1.0])[:, None] for k in keys})
    with pytest.warns(UserWarning, match="principal point .* from the centre .* cameras for images of another size"):
        load_dataset(idr)
    edit_cameras(idr, **{k: cams[k] * np.array([3.0, 3.0, 1.0, 1.0])[:, None] for k in keys})  # outside: an error
    fails(idr, "cameras.npz", keys[0], "principal point", "outside", "another size")


def test_missing_cameras_npz(idr):
    (idr / "cameras.npz").unlink()
    fails(idr, "cameras.npz", "missing")


def test_unreadable_cameras_npz(idr):
    (idr / "cameras.npz").write_bytes(b"not a zip file")
    fails(idr, "cameras.npz", "not a numpy .npz")


def test_duplicate_view_number(idr, scene):
    write_png(idr / "image" / "000001.png", linear=scene.images[1])
    fails(idr, "0001.png", "000001.png", "both view 1")


def test_hdr_requested_but_absent(idr):
    fails(idr, "image_hdr", images="hdr")


def test_unknown_layout(tmp_path):
    (tmp_path / "photos").mkdir()
    msg = fails(tmp_path, str(tmp_path), "unknown dataset layout")
    for needed in ("cameras.npz", "transforms_train.json", "poses_bounds.npy", "mask/", "images_<f>"):
        assert needed in msg


def test_missing_directory(tmp_path):
    fails(tmp_path / "nope", "nope", "no such")


def test_soft_masks_warn_and_threshold(idr, scene):
    m = scene.masks[0].astype(np.float32)
    m[0, :2] = [0.3, 0.7]                 # soft values in the background row
    write_png(idr / "mask" / "0000.png", encoded=m)
    with pytest.warns(UserWarning, match="soft mask"):
        vs = load_dataset(idr)
    assert vs.masks[0, 0, 0] == False and vs.masks[0, 0, 1] == True  # noqa: E712
    assert any("0000.png" in w and "0.5" in w for w in vs.warnings)


# ---- NeRF ----------------------------------------------------------------------------------

def test_nerf_missing_image(tmp_path, scene):
    root = write_nerf(tmp_path, scene)
    (root / "train" / "r_2.png").unlink()
    fails(root, "transforms_train.json", "frames[2]", "r_2")


def test_nerf_non_finite_matrix(tmp_path, scene):
    root = write_nerf(tmp_path, scene)
    meta = json.loads((root / "transforms_train.json").read_text())
    meta["frames"][1]["transform_matrix"][0][3] = float("inf")
    (root / "transforms_train.json").write_text(json.dumps(meta))
    fails(root, "transforms_train.json", "frames[1]", "r_1", "NaN/inf")


def test_nerf_bad_json_and_split(tmp_path, scene):
    root = write_nerf(tmp_path, scene)
    fails(root, "transforms_val.json", "transforms_train.json", split="val")
    (root / "transforms_train.json").write_text("{ not json")
    fails(root, "transforms_train.json", "unreadable JSON")


def test_nerf_empty_alpha(tmp_path, scene):
    root = write_nerf(tmp_path, scene)
    write_png(root / "train" / "r_3.png", encoded=np.zeros(scene.hw + (4,)))
    fails(root, "r_3.png", "empty")


def test_nerf_lens_distortion_and_fisheye_are_refused(tmp_path, scene):
    """instant-ngp / nerfstudio distortion keys were dropped, and distorted photos fitted as
    pinholes; zero coefficients and pinhole-like models still load."""
    root = write_nerf(tmp_path, scene)
    meta = json.loads((root / "transforms_train.json").read_text())
    (root / "transforms_train.json").write_text(json.dumps({**meta, "camera_model": "OPENCV", "k1": 0.0, "p2": 0.0}))
    assert load_dataset(root).n_views == scene.n
    (root / "transforms_train.json").write_text(json.dumps({**meta, "camera_model": "OPENCV", "k1": -0.3}))
    fails(root, "transforms_train.json", "lens distortion", "'k1': -0.3", "undistort")
    meta["frames"][2]["camera_model"] = "OPENCV_FISHEYE"
    (root / "transforms_train.json").write_text(json.dumps(meta))
    fails(root, "frames[2]", "OPENCV_FISHEYE", "pinhole")


def test_nerf_images_of_one_name_cannot_share_an_hdr_file(tmp_path, scene):
    root = write_nerf(tmp_path, scene, split="train")
    write_nerf(tmp_path, scene, split="test")
    from invrender.data.image_io import write_exr

    for i in range(scene.n):
        write_exr(root / "image_hdr" / f"r_{i}.exr", scene.images[i])
    assert load_dataset(root, split="train").n_views == scene.n
    fails(root, "image_hdr", "r_0.exr", "train", "test", "one split at a time", split="all")


# ---- LLFF ----------------------------------------------------------------------------------

def test_llff_pose_image_count_mismatch(tmp_path, scene):
    root = write_llff(tmp_path, scene)
    arr = np.load(root / "poses_bounds.npy")
    np.save(root / "poses_bounds.npy", arr[:5])
    fails(root, "poses_bounds.npy", "5 poses", "images_2", "6 images")


def test_llff_factor_mismatch(tmp_path, scene):
    root = write_llff(tmp_path, scene, factor=2)
    arr = np.load(root / "poses_bounds.npy")
    arr[:, [4, 9]] *= 1.5                 # full resolution says 3x, folder says 2x
    np.save(root / "poses_bounds.npy", arr)
    fails(root, "img_000.png", "32x24", "factor 2")
    fails(root, "images_4", "available factors: 2", factor=4)


def test_llff_non_finite_and_singular_pose(tmp_path, scene):
    root = write_llff(tmp_path, scene)
    arr = np.load(root / "poses_bounds.npy")
    bad = arr.copy()
    bad[3, 3] = np.nan
    np.save(root / "poses_bounds.npy", bad)
    fails(root, "poses_bounds.npy row 3", "img_003.png", "NaN")
    bad = arr.copy()
    bad[2, [0, 5, 10]] = 0.0              # first rotation column zeroed
    np.save(root / "poses_bounds.npy", bad)
    fails(root, "poses_bounds.npy row 2", "singular")


def test_llff_missing_mask(tmp_path, scene):
    root = write_llff(tmp_path, scene)
    (root / "masks_2" / "img_004.png").unlink()
    fails(root, "img_004.png", "missing mask")
