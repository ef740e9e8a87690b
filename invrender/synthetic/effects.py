"""Unmodelled effects for synthetic captures: named toggles, each with a strength.

Two kinds:

* *scene* effects change what Mitsuba renders (``interreflection``, ``defocus``,
  ``subsurface``, ``anisotropy``, ``near_light``) or which camera is written (``pose_error``);
* *camera* effects act on the linear image after rendering (``vignetting``, ``exposure``,
  ``noise``, ``white_balance``, ``tone_curve``, applied in that order, as light passes the lens,
  the sensor, the white balance and the response curve).

All per-view random parameters come from one seeded generator and are written into
``scene.json``, so a capture is reproducible and its truth is on record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SceneSpecError


@dataclass(frozen=True)
class EffectInfo:
    name: str
    """Effect name as used on the command line."""
    kind: str
    """``scene`` or ``camera``."""
    default_strength: float
    """Strength when given without ``=VALUE``."""
    meaning: str
    """What the strength means."""


EFFECTS: dict[str, EffectInfo] = {e.name: e for e in [
    EffectInfo("interreflection", "scene", 3.0, "extra light bounces beyond direct lighting (path max_depth = 2 + max(1, round(s)))"),
    EffectInfo("exposure", "camera", 0.5, "per-view gain 2^u, u ~ U(-s, s) in stops (geometric mean over views 1)"),
    EffectInfo("white_balance", "camera", 0.25, "per-view RGB gains exp(u), u ~ U(-s, s) per channel (geometric mean 1)"),
    EffectInfo("tone_curve", "camera", 1.5, "response f(x) = (1+s) x / (1 + s x) applied before sRGB encoding"),
    EffectInfo("vignetting", "camera", 0.6, "radial falloff (1 + s r^2)^-2, r = distance from centre / half-diagonal"),
    EffectInfo("defocus", "scene", 1.0, "thin lens, aperture radius = 0.05 s x camera distance, focused on the object centre"),
    EffectInfo("noise", "camera", 1.0, "Gaussian noise with variance 0.004 s x + 1e-5 s (shot + read), clipped at 0"),
    EffectInfo("subsurface", "scene", 1.0, "rough dielectric boundary over a homogeneous medium, mean free path 0.1 s x object.scale"),
    EffectInfo("anisotropy", "scene", 1.0, "principled 'anisotropic' = min(1, s), tangent along the azimuth about +y"),
    EffectInfo("near_light", "scene", 1.0, "point light 1.6 radii from the centre, irradiance at the centre s x 0.5 pi x mean env radiance"),
    EffectInfo("pose_error", "scene", 1.0, "written cameras rotated by ~s degrees and moved by ~0.5 s % of the distance"),
]}

CAMERA_ORDER = ["vignetting", "exposure", "noise", "white_balance", "tone_curve"]


def parse_effects(items: list[str] | dict[str, float] | None) -> dict[str, float]:
    """``["exposure", "noise=0.5"]`` -> ``{"exposure": 0.5 (default), "noise": 0.5}``, validated."""
    if not items:
        return {}
    if isinstance(items, dict):
        pairs = list(items.items())
    else:
        pairs = []
        for item in items:
            name, eq, value = item.partition("=")
            name = name.strip()
            if name not in EFFECTS:
                raise SceneSpecError(f"unknown effect {name!r}; choose from {', '.join(EFFECTS)}")
            if eq and not value.strip():
                raise SceneSpecError(f"effect {item!r}: give a strength after '=', e.g. {name}=0.5, or drop '=' "
                                     f"for the default ({EFFECTS[name].default_strength:g})")
            pairs.append((name, value if eq else EFFECTS[name].default_strength))
    out: dict[str, float] = {}
    for name, value in pairs:
        if name not in EFFECTS:
            raise SceneSpecError(f"unknown effect {name!r}; choose from {', '.join(EFFECTS)}")
        if name in out:
            raise SceneSpecError(f"effect {name} given twice; give each effect once")
        try:
            if isinstance(value, bool):
                raise ValueError
            strength = float(value)
        except (TypeError, ValueError):
            raise SceneSpecError(f"effect {name}={value!r}: strength must be a number, e.g. {name}=0.5") from None
        if not np.isfinite(strength) or strength <= 0:
            raise SceneSpecError(f"effect {name}: strength must be > 0, got {strength}")
        out[name] = float(strength)
    return out


def _geo_mean_one(log_values: np.ndarray) -> np.ndarray:
    return log_values - log_values.mean(axis=0, keepdims=True)


def sample_camera_effects(effects: dict[str, float], n_views: int, rng: np.random.Generator) -> dict:
    """Per-view parameters of the camera effects (JSON-serialisable)."""
    params: dict = {}
    if "exposure" in effects:
        s = effects["exposure"]
        stops = _geo_mean_one(rng.uniform(-s, s, n_views)) if n_views > 1 else np.zeros(1)
        params["exposure"] = {"gain": (2.0**stops).tolist()}
    if "white_balance" in effects:
        s = effects["white_balance"]
        logs = rng.uniform(-s, s, (n_views, 3))
        logs = _geo_mean_one(logs) if n_views > 1 else logs
        params["white_balance"] = {"rgb_gain": np.exp(logs).tolist()}
    if "vignetting" in effects:
        params["vignetting"] = {"k": effects["vignetting"], "model": "(1 + k r^2)^-2"}
    if "noise" in effects:
        s = effects["noise"]
        params["noise"] = {"shot": 0.004 * s, "read": 1e-5 * s, "seed": int(rng.integers(2**31))}
    if "tone_curve" in effects:
        params["tone_curve"] = {"s": effects["tone_curve"], "model": "(1+s) x / (1 + s x)"}
    return params


def vignetting_map(height: int, width: int, k: float) -> np.ndarray:
    """``[H, W]`` falloff (1 + k r^2)^-2 about the image centre, r = 1 at the corners."""
    y = (np.arange(height) + 0.5 - height / 2) / (height / 2)
    x = (np.arange(width) + 0.5 - width / 2) / (width / 2)
    r2 = (x[None, :] ** 2 + y[:, None] ** 2) / 2.0
    return (1.0 + k * r2) ** -2


def tone_curve(x: np.ndarray, s: float) -> np.ndarray:
    x = np.maximum(x, 0.0)
    return (1.0 + s) * x / (1.0 + s * x)


def apply_camera_effects(img: np.ndarray, view: int, params: dict) -> np.ndarray:
    """Apply the camera effects in *params* to a linear image ``[H, W, 3]`` of *view*."""
    out = img.astype(np.float64)
    h, w = img.shape[:2]
    if "vignetting" in params:
        out = out * vignetting_map(h, w, params["vignetting"]["k"])[..., None]
    if "exposure" in params:
        out = out * params["exposure"]["gain"][view]
    if "noise" in params:
        p = params["noise"]
        rng = np.random.default_rng([p["seed"], view])
        var = p["shot"] * np.maximum(out, 0.0) + p["read"]
        out = np.maximum(out + rng.normal(size=out.shape) * np.sqrt(var), 0.0)
    if "white_balance" in params:
        out = out * np.asarray(params["white_balance"]["rgb_gain"][view])[None, None, :]
    if "tone_curve" in params:
        out = tone_curve(out, params["tone_curve"]["s"])
    return out.astype(np.float32)


def small_rotation(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation matrix from an axis-angle vector (radians)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis_angle).as_matrix()


def perturb_poses(c2w: np.ndarray, strength: float, distance: float, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Written cameras for ``pose_error``: each rotated about its centre by
    ``s x max(0.5, |N(1, 0.3)|)`` degrees about a random axis and moved by 0.5 s % of *distance*."""
    out = c2w.copy()
    rot_deg, trans = [], []
    for i in range(len(c2w)):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(strength * max(0.5, abs(rng.normal(1.0, 0.3))))
        R = small_rotation(axis * angle)
        d = rng.normal(size=3)
        d *= 0.005 * strength * distance / np.linalg.norm(d)
        out[i, :3, :3] = R @ c2w[i, :3, :3]
        out[i, :3, 3] = c2w[i, :3, 3] + d
        rot_deg.append(float(np.rad2deg(angle)))
        trans.append(d.tolist())
    return out, {"rotation_deg": rot_deg, "translation": trans}
