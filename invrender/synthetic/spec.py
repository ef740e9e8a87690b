"""Scene descriptions for synthetic captures (``scenes/*.toml``) as dataclasses.

A TOML file has the tables ``[object]``, ``[material]``, ``[light]``, ``[camera]`` and
``[render]``; every key is a field below (unknown keys are errors, missing ones take the
defaults shown). ``load_scene_spec`` reads and validates one.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import dataclass_from_dict
from ..errors import SceneSpecError


@dataclass
class ObjectSpec:
    type: str = "torus_knot"
    """Built-in object: ``torus_knot``, ``bowl_sphere``, ``csg_statue`` or ``blob``; or
    ``mesh``, a triangle mesh read from :attr:`path`."""
    params: dict = field(default_factory=dict)
    """Keyword arguments of the object's SDF constructor (see ``invrender/synthetic/objects.py``);
    for ``mesh``, of :func:`invrender.synthetic.objects.mesh_from_file` (``subdivisions``)."""
    path: str = ""
    """The mesh file of ``type = "mesh"`` (any format trimesh reads: OBJ, PLY, STL, ...;
    relative paths: from the scene file's directory, or the working directory). It is
    centred and scaled into the object frame's unit sphere; ``+y`` is up."""
    mesh_resolution: int = 160
    """Marching-cubes grid size over the object frame's [-1.05, 1.05]^3 box."""
    scale: float = 1.7
    """World units per object-frame unit (the object frame fits in the unit sphere)."""
    center: list[float] = field(default_factory=lambda: [0.3, -0.2, 0.5])
    """World position of the object-frame origin (off-centre on purpose: loaders must normalise)."""
    rotation_y_deg: float = 0.0
    """Rotation of the object about the world +y axis, degrees."""


@dataclass
class MaterialSpec:
    albedo_a: list[float] = field(default_factory=lambda: [0.75, 0.25, 0.12])
    """Linear RGB base colour at pattern value 0."""
    albedo_b: list[float] = field(default_factory=lambda: [0.15, 0.35, 0.7])
    """Linear RGB base colour at pattern value 1."""
    albedo_pattern: dict = field(default_factory=lambda: {"type": "stripes", "frequency": 2.0})
    """Pattern mixing the two albedos (``constant``, ``stripes``, ``checker``, ``waves``)."""
    roughness_a: float = 0.25
    """GGX roughness (Disney's, alpha = roughness^2) at pattern value 0."""
    roughness_b: float = 0.6
    """GGX roughness at pattern value 1."""
    roughness_pattern: dict = field(default_factory=lambda: {"type": "checker", "frequency": 1.5})
    """Pattern mixing the two roughness values."""
    metallic: float = 0.0
    """Metallic weight of the principled BSDF (constant over the object)."""
    specular: float = 0.5
    """Principled ``specular`` (0.5 = dielectric F0 of 0.04)."""


@dataclass
class LightSpec:
    type: str = "sg_mixture"
    """``sg_mixture`` (a few spherical Gaussians + ambient), ``sun_sky``, or ``envmap`` (an
    equirect EXR, ``path``)."""
    path: str = ""
    """The EXR (or Radiance ``.hdr``) of ``type = "envmap"`` (relative paths: from the scene file's directory, or
    the working directory); Mitsuba's envmap convention, resampled to ``width``."""
    width: int = 512
    """Equirect map width (height is width / 2)."""
    intensity: float = 1.0
    """Global multiplier of the map."""
    room_radius: float = 0.0
    """0: the map is at infinity (a Mitsuba ``envmap``, the distant light the model assumes).
    > 0: the map is painted on the inside of a sphere of this radius, in units of the
    object's bounding-sphere radius, about its centre: a near-field room, seen with
    parallax from different points of the object (seen from the centre it is the map).
    It must enclose the cameras (their orbit is ``distance_factor / sin(fov / 2)`` radii)."""
    seed: int = 0
    """Seed of the random lobes (``sg_mixture``)."""
    lobes: int = 6
    """Number of SG lobes (``sg_mixture``)."""
    ambient: list[float] = field(default_factory=lambda: [0.08, 0.09, 0.1])
    """Constant RGB radiance added everywhere (``sg_mixture``)."""
    sun_elevation_deg: float = 40.0
    """Sun elevation above the horizon (``sun_sky``)."""
    sun_azimuth_deg: float = 30.0
    """Sun azimuth about +y (``sun_sky``)."""
    sun_radiance: float = 60.0
    """Peak radiance of the sun lobe (``sun_sky``)."""
    sun_sharpness: float = 1500.0
    """SG sharpness of the sun lobe (``sun_sky``); 1500 is about 1.5 degrees wide."""


@dataclass
class CameraSpec:
    views: int = 32
    """Number of views."""
    resolution: int = 128
    """Image width and height in pixels."""
    fov_deg: float = 40.0
    """Horizontal field of view."""
    distance_factor: float = 1.05
    """Camera distance = factor x the distance at which the bounding sphere fills the view."""
    elevation_min_deg: float = -15.0
    """Lowest camera elevation (cameras spiral over a band of the view sphere)."""
    elevation_max_deg: float = 65.0
    """Highest camera elevation."""


@dataclass
class RenderSpec:
    spp: int = 64
    """Samples per pixel of the photos."""
    effect_spp: int = 256
    """Samples per pixel of the two renders whose difference is ``gt/effect`` for scene effects
    (lower Monte Carlo noise than the photos, so the map shows the effect, not the noise)."""
    aov_spp: int = 16
    """Samples per pixel of the ground-truth AOVs (albedo, roughness, normal, depth)."""
    medium_spp_factor: int = 4
    """Photos of a scene with a participating medium (the ``subsurface`` effect, rendered by
    ``volpath``) take this many times ``spp``: volumetric paths are noisier per sample, and a
    capture's noise should stay a property of its camera, not a side effect of the named
    effect. Measured on scenes/knot.toml (4 views at 128², std of the difference of two seeds
    over the mean, inside the mask): clean 0.115; subsurface 0.236 at 1x (diagnosed as
    ``noise``), 0.117 at 4x."""
    seed: int = 0
    """Base seed (view i renders with seed 100003 x seed + i; effect parameters derive from it too)."""


@dataclass
class SceneSpec:
    name: str = "scene"
    """Scene name (defaults to the TOML file's stem)."""
    description: str = ""
    """One line describing the scene."""
    object: ObjectSpec = field(default_factory=ObjectSpec)
    material: MaterialSpec = field(default_factory=MaterialSpec)
    light: LightSpec = field(default_factory=LightSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    render: RenderSpec = field(default_factory=RenderSpec)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def scene_spec_from_dict(data: dict, name: str = "scene", where: str = "scene") -> SceneSpec:
    data = dict(data)
    tables = {"object": ObjectSpec, "material": MaterialSpec, "light": LightSpec,
              "camera": CameraSpec, "render": RenderSpec}
    kwargs: dict[str, Any] = {"name": data.pop("name", name), "description": data.pop("description", "")}
    for key, cls in tables.items():
        kwargs[key] = dataclass_from_dict(cls, data.pop(key, {}), f"{where} [{key}]", SceneSpecError)
    if data:
        raise SceneSpecError(f"{where}: unknown table(s) {sorted(data)}; valid: {sorted(tables)}")
    spec = SceneSpec(**kwargs)
    _check_ranges(spec, where)
    return spec


MAX_SEED = 40000
"""The largest capture seed (and ``sampler_seed``): view i renders with Mitsuba seed
100003 x seed + i, which must fit in 32 bits: at 40000, for up to 2.9 x 10^8 views."""


def _check_ranges(spec: SceneSpec, where: str) -> None:
    """A :class:`SceneSpecError` naming the table and key of the first value outside the range
    a capture can be rendered with (they were NaN cameras, cameras inside the object, mirrored
    meshes with inward normals, or Mitsuba errors after the scene was built)."""
    c, r, o, m, li = spec.camera, spec.render, spec.object, spec.material, spec.light
    checks = [
        ("camera", "views", c.views >= 1, ">= 1"),
        ("camera", "resolution", c.resolution >= 8, ">= 8"),
        ("camera", "fov_deg", 0 < c.fov_deg < 180, "in (0, 180)"),
        ("camera", "distance_factor", not 0 < c.fov_deg < 180 or c.distance_factor > math.sin(math.radians(c.fov_deg / 2)),
         f"> sin(fov_deg / 2) = {math.sin(math.radians(min(max(c.fov_deg, 0), 180) / 2)):.3f} (the cameras are "
         f"distance_factor / sin(fov_deg / 2) bounding radii from its centre: below it they are inside the object's "
         f"bounding sphere; 1 just fits the sphere in the view)"),
        ("camera", "elevation_min_deg", -90 < c.elevation_min_deg <= c.elevation_max_deg < 90,
         "<= elevation_max_deg, both strictly between -90 and 90"),
        ("render", "spp", r.spp >= 1, ">= 1"),
        ("render", "effect_spp", r.effect_spp >= 1, ">= 1"),
        ("render", "aov_spp", r.aov_spp >= 1, ">= 1"),
        ("render", "medium_spp_factor", r.medium_spp_factor >= 1, ">= 1"),
        ("render", "seed", 0 <= r.seed <= MAX_SEED, f"in [0, {MAX_SEED}] (view i renders with seed 100003 x seed + i, "
                                                    f"which Mitsuba takes as 32 bits)"),
        ("object", "scale", o.scale > 0, "> 0"),
        ("object", "mesh_resolution", o.mesh_resolution >= 16, ">= 16"),
        ("material", "roughness_a", 0 <= m.roughness_a <= 1, "in [0, 1]"),
        ("material", "roughness_b", 0 <= m.roughness_b <= 1, "in [0, 1]"),
        ("material", "metallic", 0 <= m.metallic <= 1, "in [0, 1]"),
        ("material", "specular", 0 <= m.specular <= 1, "in [0, 1]"),
        ("light", "intensity", li.intensity >= 0, ">= 0"),
        ("light", "room_radius", li.room_radius >= 0, ">= 0"),
        ("light", "width", li.width >= 8, ">= 8"),
    ]
    for table, key, ok, want in checks:
        if not ok:
            raise SceneSpecError(f"{where} [{table}].{key} = {getattr(getattr(spec, table), key)!r}: use {want}")
    for key in ("albedo_a", "albedo_b"):
        value = getattr(m, key)
        if (not isinstance(value, (list, tuple)) or len(value) != 3
                or not all(isinstance(x, (int, float)) and 0 <= x <= 1 for x in value)):
            raise SceneSpecError(f"{where} [material].{key} = {value!r}: use three linear RGB values in [0, 1]")


def load_scene_spec(path: str | Path) -> SceneSpec:
    """Read a scene TOML file (see module docstring)."""
    path = Path(path)
    if not path.exists():
        raise SceneSpecError(f"{path}: scene file not found (built-in scenes are in scenes/*.toml)")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SceneSpecError(f"{path}: invalid TOML ({e})") from None
    spec = scene_spec_from_dict(data, name=path.stem, where=str(path))
    for part in (spec.light, spec.object):
        if part.path and not Path(part.path).is_absolute() and (path.parent / part.path).exists():
            part.path = str((path.parent / part.path).resolve())
    return spec
