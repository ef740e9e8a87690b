"""invrender: physically based inverse rendering on Mitsuba 3 / Dr.Jit.

Python API (the CLI is a thin layer over these):

* :func:`load_dataset` — read an IDR/DTU, NeRF-synthetic or LLFF capture into a :class:`ViewSet`;
* :func:`synth` — render a synthetic capture with ground truth and optional effects;
* :func:`fit` — fit a neural SDF (+ IDR's neural renderer) to a capture (``invrender fit``);
* :func:`evaluate` — Chamfer and held-out image metrics of a run (``invrender eval``);
* :func:`fit_material`, :func:`fit_joint`, :func:`evaluate_material` — the material-and-light
  stage, the joint fine-tune and their metrics (``invrender fit --stage``);
* :func:`diagnose` — the sim-to-real gap: where, which effect, how far (``invrender diagnose``);
* :func:`relight`, :func:`transfer` — ``invrender relight / transfer``; files for other tools:
  ``from invrender.export.files import export`` (``invrender export``);
* :func:`doctor` — check the Mitsuba/Dr.Jit installation.

Importing the package does not import Mitsuba or Dr.Jit; the first call that needs them
chooses the variant (:mod:`invrender.variant`).
"""

from __future__ import annotations

__version__ = "0.1.0"

from .variant import prepare_llvm_quietly as _prepare_llvm_quietly

# Point Dr.Jit at a usable libLLVM now, so that even a later plain `import drjit` by the user
# does not pick up a crashing libLLVM 14/15 (this imports neither drjit nor mitsuba).
_prepare_llvm_quietly()

def synth(scene, out, **kwargs):
    """Render a synthetic capture; see :func:`invrender.synthetic.capture.synth`."""
    from .synthetic.capture import synth as _synth

    return _synth(scene, out, **kwargs)


__all__ = ["load_dataset", "synth", "fit", "evaluate", "fit_material", "fit_joint", "evaluate_material",
           "relight", "transfer", "diagnose", "doctor", "ViewSet", "load_scene_spec", "EFFECTS", "__version__"]

_LAZY = {
    "fit_material": "optim.material", "fit_joint": "optim.material", "evaluate_material": "optim.material",
    "relight": "export.relight", "transfer": "export.transfer", "diagnose": "diagnose.core",
}


def __getattr__(name: str):
    if name in ("load_dataset", "ViewSet"):
        from . import data

        return getattr(data, name)
    if name == "load_scene_spec":
        from .synthetic.spec import load_scene_spec

        return load_scene_spec
    if name == "EFFECTS":
        from .synthetic.effects import EFFECTS

        return EFFECTS
    if name == "fit":
        from .optim.trainer import fit

        return fit
    if name == "evaluate":
        from .optim.evaluate import evaluate

        return evaluate
    if name == "doctor":
        from .doctor import doctor

        return doctor
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'invrender' has no attribute {name!r}")
