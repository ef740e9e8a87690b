"""Render a multi-view synthetic capture with ground truth (``invrender synth``).

Output (IDR/DTU layout, so real IDR-preprocessed data loads the same way)::

    DIR/image/NNNN.png        8-bit sRGB photos (with the camera effects)
    DIR/mask/NNNN.png         object masks (pixel coverage >= 0.5, from the true camera)
    DIR/image_hdr/NNNN.exr    the same photos, linear float
    DIR/cameras.npz           world_mat_i = K [R|t] (4x4, OpenCV), scale_mat_i (unit sphere ->
                              bounding sphere, with a 10% margin), of the *written* cameras
    DIR/gt/mesh.ply           the rendered mesh, world coordinates
    DIR/gt/envmap.exr         the environment map as rendered (Mitsuba envmap convention)
    DIR/gt/{albedo,roughness,metallic,normal,depth}/NNNN.exr   per-view truth (true camera);
                              normal in world space, depth = camera z in world units
    DIR/gt/effect/NNNN.exr    photo minus the clean render from the written camera (linear RGB)
    DIR/gt/scene.json         every parameter: scene spec, effects and their per-view values,
                              true and written cameras, versions

The directory is assembled under a temporary name beside ``DIR`` and renamed at the end, so
an interrupted run leaves no half-written capture.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import git_hash
from ..data.image_io import write_exr, write_mask, write_png
from ..data.viewset import compose_projection
from ..errors import InvRenderError
from ..light.envmap import SGMixture, pixel_solid_angles, sg_mixture_map, sun_sky_map
from .effects import (EFFECTS, apply_camera_effects, parse_effects, perturb_poses, sample_camera_effects)
from .objects import ObjectMesh, build_object_mesh, material_at, spherical_uv_mesh
from .spec import MAX_SEED, SceneSpec, load_scene_spec

from ..render.scene import (MI_TO_CV, attributed_mesh, perspective_sensor, principled_attribute_bsdf,
                            roughness_metallic_aov_bsdf)

BOUNDING_MARGIN = 1.1
"""scale_mat radius = margin x the object's bounding radius (keeps the surface off the sphere)."""


DEFOCUS_APERTURE = 0.05
"""The ``defocus`` effect's thin-lens aperture radius per unit strength, as a fraction of the
camera's distance to the object centre (where the lens is focused)."""


@dataclass
class SynthResult:
    """What :func:`synth` wrote."""

    out_dir: Path
    n_views: int
    resolution: int
    effects: dict[str, float]
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------- geometry of the scene
def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def object_to_world(spec: SceneSpec) -> np.ndarray:
    """4x4 object frame -> world."""
    M = np.eye(4)
    M[:3, :3] = spec.object.scale * _rot_y(spec.object.rotation_y_deg)
    M[:3, 3] = spec.object.center
    return M


def camera_rig(spec: SceneSpec, n_views: int, res: int, bound_center: np.ndarray, bound_radius: float):
    """Cameras on a spiral over an elevation band, all looking at the bounding-sphere centre.

    Returns (K ``[3, 3]``, c2w ``[n, 4, 4]`` OpenCV axes, distance)."""
    cam = spec.camera
    half = math.radians(cam.fov_deg) / 2
    distance = cam.distance_factor * bound_radius / math.sin(half)
    s0, s1 = math.sin(math.radians(cam.elevation_min_deg)), math.sin(math.radians(cam.elevation_max_deg))
    golden = math.pi * (3 - math.sqrt(5))
    c2w = np.zeros((n_views, 4, 4))
    for i in range(n_views):
        sin_e = s0 + (s1 - s0) * (i + 0.5) / n_views
        cos_e = math.sqrt(max(0.0, 1 - sin_e**2))
        az = i * golden
        origin = bound_center + distance * np.array([cos_e * math.sin(az), sin_e, cos_e * math.cos(az)])
        forward = bound_center - origin
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        c2w[i, :3, 0], c2w[i, :3, 1], c2w[i, :3, 2], c2w[i, :3, 3] = right, down, forward, origin
        c2w[i, 3, 3] = 1
    f = (res / 2) / math.tan(half)
    K = np.array([[f, 0, res / 2 - 0.5], [0, f, res / 2 - 0.5], [0, 0, 1.0]])
    return K, c2w, distance


def capture_sensor(mi, K: np.ndarray, res: int, spp: int, distance: float) -> dict:
    """The sensor every capture is rendered with: the intrinsics *K* written to
    ``cameras.npz`` through :func:`invrender.render.scene.perspective_sensor` (the model's own
    camera convention), a box pixel filter, clip planes around the orbit *distance*; its pose
    is set per view. The ``defocus`` effect swaps it for a thin lens with the same field of view."""
    sensor = perspective_sensor(mi, K, np.eye(4), res, res, spp)
    sensor.update(near_clip=0.01 * distance, far_clip=10.0 * distance)
    return sensor


def _read_envmap(path: str, width: int, height: int) -> np.ndarray:
    from scipy import ndimage

    from ..data.image_io import read_envmap

    if not path:
        raise InvRenderError('[light] type = "envmap" needs path = "FILE.exr" (or a Radiance FILE.hdr)')
    p = Path(path)
    if not p.exists():
        raise InvRenderError(f"[light] path {path}: no such file")
    env = read_envmap(p).astype(np.float64)
    if env.shape[1] != 2 * env.shape[0]:
        raise InvRenderError(f"[light] path {path}: shape {env.shape}, expected an equirect map of aspect 2:1")
    if env.shape[:2] != (height, width):
        env = ndimage.zoom(env, (height / env.shape[0], width / env.shape[1], 1), order=1)
    return np.maximum(env, 0.0)


def sg_mixture_lobes(light) -> SGMixture:
    """The random lobes of an ``sg_mixture`` light (:class:`~invrender.synthetic.spec.LightSpec`,
    world frame, before ``intensity``; its ``ambient`` comes on top of them)."""
    rng = np.random.default_rng(light.seed)
    axis = rng.normal(size=(light.lobes, 3))
    axis[:, 1] = np.abs(axis[:, 1]) + 0.3  # mostly from above
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    sharpness = rng.uniform(4.0, 40.0, light.lobes)
    hue = rng.uniform(0.6, 1.0, (light.lobes, 3))
    amplitude = hue * rng.uniform(1.0, 4.0, (light.lobes, 1))
    return SGMixture(axis, sharpness, amplitude)


def environment_map(spec: SceneSpec) -> np.ndarray:
    """The procedural HDR environment ``[H, W, 3]`` (linear, Mitsuba envmap convention)."""
    light = spec.light
    width = light.width
    height = width // 2
    if light.type == "sg_mixture":
        env = sg_mixture_map(sg_mixture_lobes(light), np.asarray(light.ambient), height, width)
    elif light.type == "sun_sky":
        e, a = math.radians(light.sun_elevation_deg), math.radians(light.sun_azimuth_deg)
        sun = np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])
        env = sun_sky_map(sun, light.sun_radiance, light.sun_sharpness, np.array([0.25, 0.45, 0.9]),
                          np.array([0.9, 0.9, 0.95]), np.array([0.12, 0.1, 0.08]), height, width)
    elif light.type == "envmap":
        env = _read_envmap(light.path, width, height)
    else:
        raise InvRenderError(f"unknown light type {light.type!r}; choose sg_mixture, sun_sky or envmap")
    return (env * light.intensity).astype(np.float32)


# ---------------------------------------------------------------- Mitsuba scene assembly
def environment_emitter(mi, env: np.ndarray, room: tuple | None = None) -> dict:
    """The Mitsuba emitter of the environment map *env* ``[H, W, 3]``: at infinity
    (``envmap``) when *room* is None, else painted on the inside of the room sphere *room* =
    (centre, radius) in world units (``[light] room_radius``): an inward-facing sphere whose
    area emitter's texture, seen from its centre along ``d``, is the map's radiance along
    ``d`` in the envmap convention. Mitsuba's sphere has ``u = atan2(y, x) / 2 pi``,
    ``v = acos(z) / pi`` in its own frame, which the rotation below and the map's mirrored
    columns turn into ``u = atan2(x, -z) / 2 pi``, ``v = acos(y) / pi`` (``tests/test_synth.py``
    renders both from the centre)."""
    if room is None:
        return {"type": "envmap", "bitmap": mi.Bitmap(env), "scale": 1.0}
    center, radius = room
    to_world = np.eye(4)
    # sphere frame -> world: x_s = -z, y_s = -x, z_s = y (a rotation)
    to_world[:3, :3] = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]) * radius
    to_world[:3, 3] = center
    texture = np.ascontiguousarray(env[:, ::-1], dtype=np.float32)
    return {"type": "sphere", "flip_normals": True, "to_world": mi.ScalarTransform4f(to_world),
            "emitter": {"type": "area", "radiance": {"type": "bitmap", "bitmap": mi.Bitmap(texture), "raw": True,
                                                     "filter_type": "bilinear"}}}


class _Renderer:
    """Builds Mitsuba scenes for one capture and renders views by updating the sensor pose."""

    def __init__(self, spec: SceneSpec, mesh_world: ObjectMesh, uv: np.ndarray | None, mesh_obj_pts: np.ndarray,
                 env: np.ndarray, res: int, spp: int, K: np.ndarray, room: tuple | None = None):
        from ..variant import set_variant

        self.mi = set_variant()
        self.spec, self.res, self.spp, self.K = spec, res, spp, np.asarray(K, np.float64)
        self.mesh_world, self.uv, self.env = mesh_world, uv, env
        self.room = room
        """None: the map at infinity; else (centre, radius) of the room sphere, world units."""
        self.albedo, self.roughness, self.metallic = material_at(mesh_obj_pts, spec.material)
        self._scenes: dict[str, object] = {}
        self.integrator: dict[str, str] = {}
        """Integrator type of each cached scene (``path`` or ``volpath``)."""
        self.nonfinite = 0
        """Non-finite pixel values Mitsuba returned (set to 0; reported in scene.json)."""

    def _mesh(self, bsdf: dict, interior: dict | None = None, with_uv: bool = False):
        m = self.mesh_world
        return attributed_mesh(self.mi, "object", m.vertices, m.faces, m.normals, self.albedo, self.roughness,
                               self.metallic, bsdf, interior, self.uv if with_uv else None)

    def principled(self, anisotropic: float = 0.0) -> dict:
        return principled_attribute_bsdf(float(self.spec.material.specular), anisotropic)


    def scene(self, key: str, effects: dict[str, float], focus_distance: float, distance: float,
              near_light: dict | None):
        """A scene for *key*, cached: ``base`` (clean physics), ``effect`` (with the scene
        effects), ``neutral`` (the effect scene with every effect set to zero strength but the
        same plugins, so it consumes random numbers like ``effect`` and the difference of the
        two is the effect, not Monte Carlo noise), ``near_light`` (the effect scene lit by the
        near light alone), ``aov_rm`` (roughness/metallic as albedo).

        The near light is rendered apart from the environment and the two images added (light
        transport is linear in the emitters). In one scene Mitsuba would pick one of the two
        emitters per light sample: the photos' noise was then 0.042 against a clean capture's
        0.031 (absolute, inside the mask), now 0.032 (``scripts/measure_capture_noise.py``)."""
        if key in self._scenes:
            return self._scenes[key]
        mi = self.mi
        sensor = capture_sensor(mi, self.K, self.res, self.spp, distance)
        integrator: dict = {"type": "path", "max_depth": 2, "hide_emitters": True}
        bsdf, interior, with_uv = self.principled(), None, False
        emitters: dict = {"env": environment_emitter(mi, self.env, self.room)}
        if key in ("effect", "neutral", "near_light"):
            on = key in ("effect", "near_light")
            if "interreflection" in effects and on:
                integrator["max_depth"] = 2 + max(1, int(round(effects["interreflection"])))
            if "defocus" in effects:
                # Mitsuba's thin lens has no principal-point offset (the capture's is 0)
                for key_pp in ("principal_point_offset_x", "principal_point_offset_y"):
                    if abs(sensor.pop(key_pp)) > 1e-9:
                        raise ValueError("defocus needs the principal point at the image centre")
                sensor["type"] = "thinlens"
                sensor["aperture_radius"] = (DEFOCUS_APERTURE * effects["defocus"] if on else 1e-7) * distance
                sensor["focus_distance"] = focus_distance
            if "anisotropy" in effects:
                bsdf, with_uv = self.principled(min(1.0, effects["anisotropy"]) if on else 0.0), True
            if "subsurface" in effects and on:
                mfp = 0.1 * effects["subsurface"] * self.spec.object.scale
                bsdf = {"type": "roughdielectric", "alpha": 0.15, "int_ior": 1.45, "ext_ior": 1.0}
                interior = {"type": "homogeneous", "sigma_t": 1.0 / mfp,
                            "albedo": {"type": "rgb", "value": np.clip(self.albedo.mean(0) ** 0.25, 0, 0.99).tolist()}}
                integrator = {"type": "volpath", "max_depth": 64, "rr_depth": 16, "hide_emitters": True}
            if key == "near_light":
                if near_light is None:
                    raise ValueError("the near_light scene needs the near light's position and intensity")
                emitters = {"near_light": {"type": "point", "position": near_light["position"],
                                           "intensity": {"type": "rgb", "value": near_light["intensity"]}}}
        elif key == "aov_rm":
            bsdf = roughness_metallic_aov_bsdf()
        scene_dict = {"type": "scene", "integrator": integrator, "sensor": sensor,
                      "object": self._mesh(bsdf, interior, with_uv), **emitters}
        scene = mi.load_dict(scene_dict)
        self.integrator[key] = integrator["type"]
        self._scenes[key] = (scene, mi.traverse(scene))
        return self._scenes[key]

    def render(self, scene_and_params, c2w_cv: np.ndarray, seed: int, spp: int | None = None,
               integrator=None) -> np.ndarray:
        mi = self.mi
        scene, params = scene_and_params
        params["sensor.to_world"] = mi.ScalarTransform4f(c2w_cv @ MI_TO_CV)
        params.update()
        img = np.array(mi.render(scene, seed=seed, spp=spp or self.spp, integrator=integrator), dtype=np.float32)
        bad = ~np.isfinite(img)
        if bad.any():  # rare NaN samples of Mitsuba's BSDFs: drop them, keep count
            self.nonfinite += int(bad.sum())
            img[bad] = 0.0
        return img


def _progress(iterable, total: int, desc: str, quiet: bool):
    if quiet:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit="view", leave=False)


# ---------------------------------------------------------------- main entry point
def synth(
    scene: str | Path | SceneSpec,
    out: str | Path,
    views: int | None = None,
    res: int | None = None,
    spp: int | None = None,
    effects: list[str] | dict[str, float] | None = None,
    seed: int | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    sampler_seed: int | None = None,
) -> SynthResult:
    """Render a synthetic multi-view capture of *scene* (a TOML path or a SceneSpec) into *out*.

    ``effects`` is a list like ``["exposure", "noise=0.5"]`` or a dict name -> strength (see
    :data:`invrender.synthetic.effects.EFFECTS`). ``seed`` draws the effects' random parameters
    (the pose perturbations, per-view gains and colour casts, the near light's direction, the
    noise) and by default the Monte Carlo samples too; the cameras do not depend on it; ``sampler_seed`` gives
    the samples their own seed (the same capture with other render noise). Returns a
    :class:`SynthResult`.
    """
    t_start = time.perf_counter()
    spec = scene if isinstance(scene, SceneSpec) else load_scene_spec(scene)
    effects = parse_effects(effects)
    n_views = int(spec.camera.views if views is None else views)
    res = int(spec.camera.resolution if res is None else res)
    spp = int(spec.render.spp if spp is None else spp)
    seed = int(spec.render.seed if seed is None else seed)
    if n_views < 1 or res < 8 or spp < 1 or not 0 <= seed <= MAX_SEED or (
            sampler_seed is not None and not 0 <= int(sampler_seed) <= MAX_SEED):
        raise InvRenderError(f"need views >= 1, res >= 8, spp >= 1, 0 <= seed (and sampler_seed) <= {MAX_SEED} "
                             f"(got {n_views}, {res}, {spp}, {seed}, {sampler_seed})")
    given, out = out, Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise InvRenderError(f"--out {given} is a file; give a directory")
    # synth replaces its --out whole: never a folder that holds the working directory, nor
    # one that is not a capture (it removed everything in `--out .`)
    if out == Path.cwd().resolve() or out in Path.cwd().resolve().parents:
        raise InvRenderError(f"--out {given} is or holds the current directory, which synth would replace; "
                             f"give a new folder, e.g. --out captures/{spec.name}")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise InvRenderError(f"{given} exists and is not empty; choose another --out or pass --overwrite")
        if not (out / "gt" / "scene.json").is_file():
            raise InvRenderError(f"--overwrite {given}: it is not a capture synth wrote (no gt/scene.json), and "
                                 f"--overwrite replaces only those; choose another --out")
    timings: dict[str, float] = {}
    rng = np.random.default_rng(seed)

    # object, world placement, bounding sphere
    t0 = time.perf_counter()
    mesh_obj = build_object_mesh(spec.object.type, spec.object.params, spec.object.mesh_resolution,
                                 spec.object.path)
    uv = None
    if "anisotropy" in effects:
        mesh_obj, uv = spherical_uv_mesh(mesh_obj)
    M = object_to_world(spec)
    v_world = mesh_obj.vertices @ M[:3, :3].T + M[:3, 3]
    n_world = mesh_obj.normals @ _rot_y(spec.object.rotation_y_deg).T
    mesh_world = ObjectMesh(v_world, mesh_obj.faces, n_world)
    lo, hi = v_world.min(0), v_world.max(0)
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(v_world - center, axis=-1).max()) * BOUNDING_MARGIN
    scale_mat = np.eye(4)
    scale_mat[:3, :3] *= radius
    scale_mat[:3, 3] = center
    timings["mesh"] = time.perf_counter() - t0

    K, c2w_true, distance = camera_rig(spec, n_views, res, center, radius)
    room = None
    if spec.light.room_radius < 0:
        raise InvRenderError(f"[light] room_radius = {spec.light.room_radius}: give 0 (a distant map) or a radius")
    if spec.light.room_radius > 0:
        room = (center.tolist(), spec.light.room_radius * radius)
        if room[1] <= 1.01 * distance:
            raise InvRenderError(f"[light] room_radius = {spec.light.room_radius} puts the room inside the "
                                 f"camera orbit ({distance / radius:.2f} bounding radii): give more than "
                                 f"{1.01 * distance / radius:.2f}, or lower [camera] distance_factor")
    c2w_written, pose_info = c2w_true, None
    if "pose_error" in effects:
        c2w_written, pose_info = perturb_poses(c2w_true, effects["pose_error"], distance, rng)
    camera_params = sample_camera_effects(effects, n_views, rng)
    env = environment_map(spec)
    near_light = None
    if "near_light" in effects:
        d = rng.normal(size=3)
        d[1] = abs(d[1]) + 0.5
        d /= np.linalg.norm(d)
        d_light = 1.6 * radius
        mean_env = float((env.mean(-1) * pixel_solid_angles(*env.shape[:2])).sum() / (4 * np.pi))
        irradiance = effects["near_light"] * 0.5 * np.pi * mean_env
        near_light = {"position": (center + d_light * d).tolist(),
                      "intensity": [irradiance * d_light**2] * 3}

    tmp_dir = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp_dir.exists():
        shutil.rmtree(tmp_dir)
    try:
        for sub in ["image", "mask", "image_hdr", "gt/albedo", "gt/roughness", "gt/metallic", "gt/normal",
                    "gt/depth", "gt/effect"]:
            (tmp_dir / sub).mkdir(parents=True, exist_ok=True)

        t0 = time.perf_counter()
        renderer = _Renderer(spec, mesh_world, uv, mesh_obj.vertices, env, res, spp, K, room)
        mi = renderer.mi
        scene_effects = [e for e in effects if EFFECTS[e].kind == "scene" and e != "pose_error"]
        base = renderer.scene("base", {}, distance, distance, None)
        effect_scene = renderer.scene("effect", effects, distance, distance, None) if scene_effects else None
        neutral_scene = renderer.scene("neutral", effects, distance, distance, None) if scene_effects else None
        point_scene = renderer.scene("near_light", effects, distance, distance, near_light) if near_light else None

        def render_effect(c2w: np.ndarray, view_seed: int, n_spp: int) -> np.ndarray:
            """The effect scene's radiance [H, W, 3]: environment part plus near-light part."""
            img = renderer.render(effect_scene, c2w, view_seed, spp=n_spp)[..., :3]
            if point_scene is not None:
                img = img + renderer.render(point_scene, c2w, view_seed, spp=n_spp)[..., :3]
            return img

        rm_scene = renderer.scene("aov_rm", {}, distance, distance, None)
        aov = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal,pos:position",
                            "inner": {"type": "path", "max_depth": 1, "hide_emitters": True}})
        aov_rm = mi.load_dict({"type": "aov", "aovs": "rm:albedo",
                               "inner": {"type": "path", "max_depth": 1, "hide_emitters": True}})
        timings["scene_load"] = time.perf_counter() - t0
        volumetric = renderer.integrator.get("effect") == "volpath"
        photo_spp = spp * max(1, spec.render.medium_spp_factor) if volumetric else spp

        t0 = time.perf_counter()
        coverage_total = 0.0
        for i in _progress(range(n_views), n_views, f"synth {spec.name}", quiet):
            name = f"{i:04d}"
            view_seed = (seed if sampler_seed is None else int(sampler_seed)) * 100003 + i
            rgba = renderer.render(base, c2w_true[i], view_seed)  # [H, W, 4]
            clean = rgba[..., :3]
            alpha = rgba[..., 3]
            mask = alpha >= 0.5
            coverage_total += float(mask.mean())
            physical = render_effect(c2w_true[i], view_seed, photo_spp) if effect_scene else clean
            photo = apply_camera_effects(physical, i, camera_params)
            if effect_scene is not None or pose_info is not None:
                # E[with] - E[without], both at effect_spp with the same seed
                hi = spec.render.effect_spp
                with_hi = render_effect(c2w_true[i], view_seed, hi) if effect_scene \
                    else renderer.render(base, c2w_true[i], view_seed, spp=hi)[..., :3]
                without_hi = renderer.render(neutral_scene or base, c2w_written[i], view_seed, spp=hi)[..., :3]
                effect_map = apply_camera_effects(with_hi, i, camera_params) - without_hi
            else:
                effect_map = photo - clean
            write_png(tmp_dir / "image" / f"{name}.png", photo)
            write_exr(tmp_dir / "image_hdr" / f"{name}.exr", photo)
            write_mask(tmp_dir / "mask" / f"{name}.png", mask)
            write_exr(tmp_dir / "gt" / "effect" / f"{name}.exr", effect_map)

            a = renderer.render(base, c2w_true[i], view_seed, spp=spec.render.aov_spp, integrator=aov)
            cov = a[..., 3:4]
            inv = np.where(cov > 0, 1.0 / np.maximum(cov, 1e-6), 0.0)
            albedo, normal, pos = a[..., 4:7] * inv, a[..., 7:10] * inv, a[..., 10:13] * inv
            normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-8)
            depth = np.where(cov[..., 0] > 0, (pos - c2w_true[i, :3, 3]) @ c2w_true[i, :3, 2], 0.0)
            r = renderer.render(rm_scene, c2w_true[i], view_seed, spp=spec.render.aov_spp, integrator=aov_rm)
            rm = r[..., 4:7] * np.where(r[..., 3:4] > 0, 1.0 / np.maximum(r[..., 3:4], 1e-6), 0.0)
            write_exr(tmp_dir / "gt" / "albedo" / f"{name}.exr", albedo)
            write_exr(tmp_dir / "gt" / "roughness" / f"{name}.exr", {"Y": rm[..., 0]})
            write_exr(tmp_dir / "gt" / "metallic" / f"{name}.exr", {"Y": rm[..., 1]})
            write_exr(tmp_dir / "gt" / "normal" / f"{name}.exr", normal)
            write_exr(tmp_dir / "gt" / "depth" / f"{name}.exr", {"Z": depth.astype(np.float32)})
        timings["render"] = time.perf_counter() - t0

        cams = {}
        for i in range(n_views):
            cams[f"world_mat_{i}"] = compose_projection(K, c2w_written[i])
            cams[f"scale_mat_{i}"] = scale_mat
        np.savez(tmp_dir / "cameras.npz", **cams)
        import trimesh

        trimesh.Trimesh(v_world, mesh_obj.faces, vertex_normals=n_world, process=False).export(tmp_dir / "gt" / "mesh.ply")
        write_exr(tmp_dir / "gt" / "envmap.exr", env)
        meta = {
            "scene": spec.to_dict(),
            "views": n_views, "resolution": res, "spp": spp, "photo_spp": photo_spp, "seed": seed,
            "sampler_seed": seed if sampler_seed is None else int(sampler_seed),
            "effects": {name: {"strength": s, "kind": EFFECTS[name].kind, "meaning": EFFECTS[name].meaning}
                        for name, s in effects.items()},
            "effect_params": {**camera_params,
                              **({"pose_error": pose_info} if pose_info else {}),
                              **({"near_light": near_light} if near_light else {})},
            "bounding_sphere": {"center": center.tolist(), "radius": radius, "margin": BOUNDING_MARGIN},
            "object_to_world": M.tolist(),
            "intrinsics": K.tolist(),
            "c2w_true": c2w_true.tolist(),
            "c2w_written": np.asarray(c2w_written).tolist(),
            "camera_convention": "OpenCV: x right, y down, z forward; K pixel centres at integer coordinates",
            "envmap_convention": "Mitsuba envmap, +y up: u = atan2(x, -z) / 2pi, v = acos(y) / pi",
            "room": None if room is None else {"center": room[0], "radius": room[1],
                                               "meaning": "gt/envmap.exr painted inside this sphere (world units)"},
            "mask_coverage_mean": coverage_total / n_views,
            "nonfinite_pixel_values_zeroed": renderer.nonfinite,
            "versions": {"mitsuba": mi.__version__, "variant": mi.variant(), "git": git_hash()},
        }
        (tmp_dir / "gt" / "scene.json").write_text(json.dumps(meta, indent=1))
        if out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp_dir, out)
    finally:
        if tmp_dir.exists():
            shutil.rmtree(tmp_dir, ignore_errors=True)
    return SynthResult(out, n_views, res, effects, time.perf_counter() - t_start, timings)
