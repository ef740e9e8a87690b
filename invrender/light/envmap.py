"""Equirectangular environment maps in Mitsuba's ``envmap`` convention, and procedural HDR maps.

Mitsuba's ``envmap`` looks a world direction ``d = (x, y, z)`` (``+y`` up, identity
``to_world``) up at ``u = atan2(x, -z) / 2pi`` (wrapped to [0, 1)), ``v = acos(y) / pi`` and
interpolates bilinearly with pixel ``(row, col)`` of an ``[H, W, 3]`` map centred at
``u = (col + .5) / W`` but ``v = row / (H - 1)``: the first and last rows sit *on* the poles
(measured on Mitsuba 3.9.1, ``tests/test_envmap.py``).
:func:`equirect_directions` is the inverse map, so a map made by evaluating a function of
direction at those directions is what Mitsuba shows in that direction
(``tests/test_envmap.py`` checks it against a render).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def equirect_directions(height: int, width: int) -> np.ndarray:
    """Unit world directions at the pixel centres of an equirect map, ``[H, W, 3]``."""
    v = np.arange(height) / (height - 1)
    u = (np.arange(width) + 0.5) / width
    theta = v[:, None] * np.pi  # from +y
    phi = u[None, :] * 2.0 * np.pi
    sin_t = np.sin(theta)
    x = sin_t * np.sin(phi)
    y = np.cos(theta) * np.ones_like(phi)
    z = -sin_t * np.cos(phi)
    return np.stack([x, y, z], axis=-1)


def direction_to_uv(d: np.ndarray) -> np.ndarray:
    """World directions ``[..., 3]`` -> equirect ``(u, v)`` in [0, 1), ``[..., 2]``."""
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    u = np.arctan2(d[..., 0], -d[..., 2]) / (2.0 * np.pi)
    u = u - np.floor(u)
    v = np.arccos(np.clip(d[..., 1], -1.0, 1.0)) / np.pi
    return np.stack([u, v], axis=-1)


def pixel_solid_angles(height: int, width: int) -> np.ndarray:
    """Solid angle of each equirect pixel, ``[H, W]`` (sums to 4pi); row i spans polar angles
    (i -+ 1/2) pi / (H - 1), clipped at the poles."""
    theta0 = np.clip((np.arange(height) - 0.5) / (height - 1), 0, 1) * np.pi
    theta1 = np.clip((np.arange(height) + 0.5) / (height - 1), 0, 1) * np.pi
    band = (np.cos(theta0) - np.cos(theta1)) * (2.0 * np.pi / width)
    return np.repeat(band[:, None], width, axis=1)


@dataclass(frozen=True)
class SGMixture:
    """Spherical-Gaussian lobes ``G(d) = amplitude * exp(sharpness * (axis . d - 1))``."""

    axis: np.ndarray
    """Unit lobe axes ``[K, 3]`` (world, +y up)."""
    sharpness: np.ndarray
    """Lobe sharpness ``[K]`` (1/rad^2 roughly; larger is narrower)."""
    amplitude: np.ndarray
    """Linear RGB amplitude ``[K, 3]``."""

    def radiance(self, d: np.ndarray) -> np.ndarray:
        """Radiance in directions ``[..., 3]`` -> ``[..., 3]``."""
        cos = np.einsum("...c,kc->...k", d, self.axis)
        w = np.exp(self.sharpness * (cos - 1.0))
        return np.einsum("...k,kc->...c", w, self.amplitude)


def sg_mixture_map(mixture: SGMixture, ambient: np.ndarray, height: int, width: int) -> np.ndarray:
    """Equirect map ``[H, W, 3]`` of an SG mixture plus a constant ambient RGB term."""
    d = equirect_directions(height, width)
    return (mixture.radiance(d) + np.asarray(ambient)[None, None, :]).astype(np.float32)


def sun_sky_map(
    sun_direction: np.ndarray,
    sun_radiance: float,
    sun_sharpness: float,
    zenith_rgb: np.ndarray,
    horizon_rgb: np.ndarray,
    ground_rgb: np.ndarray,
    height: int,
    width: int,
) -> np.ndarray:
    """A sun-and-sky-like HDR map ``[H, W, 3]``: sky blending from horizon to zenith colour,
    a brighter circumsolar region, a dark ground below the horizon, and a sharp sun lobe."""
    d = equirect_directions(height, width)
    s = np.asarray(sun_direction, np.float64)
    s = s / np.linalg.norm(s)
    y = d[..., 1:2]
    elev = np.clip(y, 0.0, 1.0)
    t = elev ** 0.5
    sky = (1.0 - t) * np.asarray(horizon_rgb) + t * np.asarray(zenith_rgb)
    cos_sun = np.einsum("hwc,c->hw", d, s)[..., None]
    circumsolar = 0.6 * np.exp(8.0 * (cos_sun - 1.0)) * np.asarray(horizon_rgb)
    # smooth horizon transition (about 3 degrees wide)
    w_sky = 1.0 / (1.0 + np.exp(-y / 0.03))
    env = w_sky * (sky + circumsolar) + (1.0 - w_sky) * np.asarray(ground_rgb)
    sun = sun_radiance * np.exp(sun_sharpness * (cos_sun - 1.0))
    env = env + sun * np.array([1.0, 0.95, 0.85])
    return env.astype(np.float32)
