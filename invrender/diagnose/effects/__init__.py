"""The effect library: for each unmodelled effect, (a) a signature statistic computed from
the residual and (b) a model extension with its own fitted parameters.

Every extension predicts the whole image of every view; parameters shared by all views are
fitted on the training views, per-view parameters on each view's fit pixels (see
:class:`invrender.diagnose.where.Split`). Extensions act on the model's *object layer*
``O = coverage x radiance``; the image is ``O + (1 - coverage) x background``. Each also
refits a per-channel gain of the object layer (the brief light/material refit: the
albedo-light scale is the part of the material a new effect shifts first); the diagnosis
measures each against that refit alone (``scale_refit``, :func:`invrender.diagnose.core.analyse`).

Signatures are dimensionless where possible (correlations, fractions of explained
residual) and each has a threshold above which the effect is *supported*; the thresholds
are module constants with their reasoning beside them.

The library is split by what an effect acts on: :mod:`.base` (the analysis context, what a
signature and an extension return, robust fits), :mod:`.noise` (the noise floor and the
``noise`` effect), :mod:`.camera` (exposure, white balance, tone curve, vignetting),
:mod:`.lens` (defocus), :mod:`.pose` (pose error), :mod:`.transport` (subsurface,
interreflection, anisotropy, shadowing, near light) and :mod:`.baked` (the evidence that a fit
absorbed an effect into its albedo). This package re-exports what the rest of
:mod:`invrender.diagnose` and its users import; helpers whose names start with ``_`` and the
module constants stay in their module (set a constant there, for example
``invrender.diagnose.effects.camera.CONTRAST_RADIUS``).
"""

from __future__ import annotations

from .base import (
    CORRELATION_SUPPORT, EFFECT_NAMES, Context, Effect, Extension, Signature, channel_gain, corr, fold_context,
    l1, l1_lstsq, l1_nnls, light_outside_silhouette, refit_gain, view_direction_r2,
)
from .noise import (
    ColourSplit, Noise, colour_split, extra_noise, floor_l1, floor_share_along_colour, floor_variance,
    measured_noise, nominal_variance,
)
from .camera import Exposure, ToneCurve, Vignetting, WhiteBalance, follows_viewpoint
from .lens import Defocus
from .pose import PoseError
from .transport import (Anisotropy, Interreflection, NearLight, Shadowing, Subsurface, back_shading, behind_shading,
                        diffuse_shading)

LIBRARY: dict[str, Effect] = {e.name: e for e in [
    Interreflection(), Shadowing(), Exposure(), WhiteBalance(), ToneCurve(), Vignetting(), Defocus(), Noise(),
    Subsurface(), Anisotropy(), NearLight(), PoseError()]}
"""Every effect of the library by name, in the order of :data:`EFFECT_NAMES`."""
assert list(LIBRARY) == EFFECT_NAMES

__all__ = [
    "CORRELATION_SUPPORT", "EFFECT_NAMES", "LIBRARY", "Context", "Effect", "Extension", "Signature",
    "Anisotropy", "Defocus", "Exposure", "Interreflection", "NearLight", "Noise", "PoseError", "Shadowing",
    "Subsurface", "ToneCurve", "Vignetting", "WhiteBalance",
    "ColourSplit", "back_shading", "behind_shading", "channel_gain", "colour_split", "corr", "diffuse_shading", "extra_noise",
    "floor_l1", "floor_share_along_colour", "floor_variance", "fold_context", "follows_viewpoint", "l1", "l1_lstsq",
    "l1_nnls", "light_outside_silhouette", "measured_noise", "nominal_variance", "refit_gain", "view_direction_r2",
]
