"""Sim-to-real gap diagnosis: where the residual between photos and the fitted model lies,
which unmodelled effect causes it, and how far it shrinks once that effect is modelled
(``invrender diagnose``)."""

from .core import DiagnoseConfig, diagnose
from .effects import EFFECT_NAMES

__all__ = ["DiagnoseConfig", "diagnose", "EFFECT_NAMES"]
