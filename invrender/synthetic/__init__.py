"""Procedural synthetic captures with ground truth and named effects.

The entry point is :func:`invrender.synth` (:func:`invrender.synthetic.capture.synth`); the
package is named ``synthetic`` so that ``invrender.synth`` stays a plain function.
"""

from .effects import EFFECTS, parse_effects
from .spec import SceneSpec, load_scene_spec

__all__ = ["EFFECTS", "parse_effects", "SceneSpec", "load_scene_spec"]
