"""Sim-to-real gap diagnosis: where the residual between photos and the fitted model lies,
which unmodelled effect causes it, and how far it shrinks once that effect is modelled
(``invrender diagnose``)."""

from .core import DiagnoseConfig, Prepared, analyse, diagnose, make_context, prepare
from .effects import EFFECT_NAMES, LIBRARY

__all__ = ["DiagnoseConfig", "Prepared", "analyse", "diagnose", "make_context", "prepare", "EFFECT_NAMES", "LIBRARY"]
