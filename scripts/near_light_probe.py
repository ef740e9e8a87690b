"""The `near_light` signature of captures against one run, as `diagnose` computes it: the
measurement behind docs/benchmarks.md, twenty-third session (the near light's L1 solver).

    python scripts/near_light_probe.py RUN CAPTURE [CAPTURE ...] [--buffers DIR] [--json OUT]

For each CAPTURE (made by `invrender synth`, diagnosed against RUN as `diagnose` does) it
prints the light position the search finds, its distance from the centre, the diffuse and
specular intensities, and the signature: the share of the training L1 the point light
leaves below a plain per-channel gain (supported above ``NearLight.EXPLAINED``). Run it with
two versions of the package (``PYTHONPATH=/path/to/checkout``) to compare their solvers on
the same renders; the output names the package's git commit and whether its tree is dirty.

``--buffers DIR``: keep the renders there (``NAME.pkl``) and reuse them on the next run (the
renders do not depend on the diagnosis code).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.diagnose.core import SharedRenders
from invrender.diagnose.effects import LIBRARY

from glossy_limits_probe import load  # noqa: E402  (scripts/ is first on the path of a script)


def package_version() -> str:
    """The git commit of the imported package's checkout, ``+dirty`` when it has changes."""
    root = Path(invrender.__file__).resolve().parent.parent
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "invrender"], capture_output=True, text=True).stdout.strip()
    return f"{root} @ {head or '?'}{'+dirty' if dirty else ''}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("captures", nargs="+")
    ap.add_argument("--buffers", default=None, help="keep / reuse the renders here")
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args()
    print(f"package: {package_version()}", flush=True)
    shared = SharedRenders(args.run)
    keep = Path(args.buffers) if args.buffers else None
    effect = LIBRARY["near_light"]
    rows = []
    for capture in map(Path, args.captures):
        _, ctx = load(args.run, capture, shared, keep)  # the renders kept / reused as the glossy probe does
        t0 = time.perf_counter()
        pos, coef, explained = effect._fit(ctx)
        seconds = time.perf_counter() - t0
        row = {"capture": capture.name, "position_norm": np.round(pos, 3).tolist(),
               "distance_from_centre": round(float(np.linalg.norm(pos)), 3),
               "diffuse_intensity_rgb": coef[:, 1].round(4).tolist(), "specular_intensity_rgb": coef[:, 2].round(4).tolist(),
               "explained_beyond_gain": round(float(explained), 4), "supported": bool(explained > effect.EXPLAINED),
               "seconds_fit": round(seconds, 1)}
        rows.append(row)
        print(f"{row['capture']:34s} explained {row['explained_beyond_gain']:+.4f} "
              f"({'supported' if row['supported'] else 'not supported'}), light {row['distance_from_centre']:.2f} from "
              f"the centre at {row['position_norm']}, diffuse {row['diffuse_intensity_rgb']} specular "
              f"{row['specular_intensity_rgb']}; {seconds:.0f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"package": package_version(), "run": args.run, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
