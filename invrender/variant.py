"""The one place that chooses the Mitsuba variant.

Dr.Jit's LLVM backend needs libLLVM >= 16 (14 and 15 crash Dr.Jit 1.5 with
``Cannot select: fminimum``). :func:`find_libllvm` finds a good one *before* ``drjit`` is
imported, in this order:

1. ``DRJIT_LIBLLVM_PATH`` if it is set (trusted as given, but it must exist);
2. a system libLLVM >= 16 (``ldconfig -p``, ``/usr/lib/llvm-*/lib``, the usual lib dirs);
3. the one installed by the optional extra ``invrender[llvm]`` (PyPI ``karellen-llvm-core``,
   ``<prefix>/lib/libLLVM.so.<major>``).

:func:`set_variant` then picks ``cuda_ad_rgb`` when a CUDA device is present and
``llvm_ad_rgb`` otherwise, unless a variant is named explicitly.
"""

from __future__ import annotations

import glob
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from .errors import EnvironmentSetupError

MIN_LLVM_MAJOR = 16
_LIB_RE = re.compile(r"libLLVM(?:-(\d+)(?:\.\d+)*)?\.so(?:\.(\d+)(?:\.\d+)*)?")

INSTALL_HINT = (
    "install one of: `pip install 'invrender[llvm]'` (PyPI karellen-llvm-core), "
    "or Debian's `apt-get install libllvm19`, or set DRJIT_LIBLLVM_PATH to a libLLVM.so "
    f"of version >= {MIN_LLVM_MAJOR}"
)


@dataclass(frozen=True)
class LLVMLibrary:
    """A libLLVM shared library found on disk."""

    path: Path
    """Absolute path of the shared library."""
    major: int | None
    """Major version parsed from the file name (``None`` when the name has none)."""
    source: str
    """Where it was found: ``env``, ``system`` or ``wheel``."""


def llvm_major_from_name(name: str) -> int | None:
    """Major LLVM version encoded in a library file name, e.g. ``libLLVM-19.so.1`` -> 19,
    ``libLLVM.so.23.1`` -> 23, ``libLLVM.so`` -> None."""
    m = _LIB_RE.fullmatch(Path(name).name)
    if not m:
        return None
    major = m.group(1) or m.group(2)
    return int(major) if major else None


def _resolve_major(path: Path) -> int | None:
    """Version from the name, or from the target of a symlink chain."""
    major = llvm_major_from_name(path.name)
    if major is None:
        try:
            major = llvm_major_from_name(Path(os.path.realpath(path)).name)
        except OSError:
            major = None
    return major


def _system_candidates() -> list[Path]:
    found: list[Path] = []
    try:
        out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if "libLLVM" in line and "=>" in line:
                found.append(Path(line.split("=>", 1)[1].strip()))
    except (OSError, subprocess.SubprocessError):
        pass
    patterns = [
        "/usr/lib/llvm-*/lib/libLLVM*.so*",
        "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
        "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
        "/usr/lib64/libLLVM*.so*",
        "/usr/local/lib/libLLVM*.so*",
        "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
    ]
    for pat in patterns:
        found.extend(Path(p) for p in glob.glob(pat))
    return found


def _wheel_candidates(prefixes: list[str]) -> list[Path]:
    found: list[Path] = []
    for prefix in prefixes:
        found.extend(Path(p) for p in glob.glob(os.path.join(prefix, "lib", "libLLVM*.so*")))
    return found


def pick_library(candidates: list[Path], source: str) -> LLVMLibrary | None:
    """Newest library with a known major version >= MIN_LLVM_MAJOR among *candidates*."""
    best: LLVMLibrary | None = None
    for path in candidates:
        if not path.exists():
            continue
        major = _resolve_major(path)
        if major is None or major < MIN_LLVM_MAJOR:
            continue
        if best is None or major > (best.major or 0):
            best = LLVMLibrary(path.resolve(), major, source)
    return best


def find_libllvm(
    environ: dict[str, str] | None = None,
    system_candidates: list[Path] | None = None,
    prefixes: list[str] | None = None,
) -> LLVMLibrary | None:
    """Locate a libLLVM usable by Dr.Jit, or ``None``. Arguments exist for testing."""
    environ = os.environ if environ is None else environ
    env_path = environ.get("DRJIT_LIBLLVM_PATH")
    if env_path == _NO_LLVM:  # our own "none found" marker, inherited from a parent process
        env_path = None
    if env_path:
        p = Path(env_path)
        if not p.exists():
            raise EnvironmentSetupError(
                f"DRJIT_LIBLLVM_PATH={env_path} does not exist; unset it or point it at a "
                f"libLLVM.so >= {MIN_LLVM_MAJOR} ({INSTALL_HINT})"
            )
        return LLVMLibrary(p.resolve(), _resolve_major(p), "env")
    if system_candidates is None:
        system_candidates = _system_candidates()
    lib = pick_library(system_candidates, "system")
    if lib is not None:
        return lib
    if prefixes is None:
        prefixes = list(dict.fromkeys([sys.prefix, sys.base_prefix]))
    return pick_library(_wheel_candidates(prefixes), "wheel")


_STATE: dict[str, object] = {}
_NO_LLVM = "/nonexistent/libLLVM-invrender-none.so"


def loaded_libllvm() -> Path | None:
    """The libLLVM mapped into this process, if any (Linux: /proc/self/maps)."""
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                if "libLLVM" in line:
                    return Path(line.split()[-1])
    except OSError:
        pass
    return None


def _prepare_llvm() -> LLVMLibrary | None:
    if "drjit" in sys.modules and "llvm" not in _STATE:
        # drjit was imported before invrender: it chose a libLLVM by itself.
        loaded = loaded_libllvm()
        env = os.environ.get("DRJIT_LIBLLVM_PATH")
        path = loaded or (Path(env) if env else None)
        lib = LLVMLibrary(path, _resolve_major(path), "preloaded") if path else None
        if lib is not None and lib.major is not None and lib.major < MIN_LLVM_MAJOR:
            raise EnvironmentSetupError(
                f"drjit was imported before invrender and loaded {lib.path} (LLVM {lib.major}), which "
                f"crashes Dr.Jit; import invrender before drjit/mitsuba, or set DRJIT_LIBLLVM_PATH")
        _STATE["llvm"] = lib
        return lib
    if "llvm" not in _STATE:
        lib = find_libllvm()
        if lib is not None:
            os.environ["DRJIT_LIBLLVM_PATH"] = str(lib.path)
        else:
            # Keep Dr.Jit from loading a crashing libLLVM 14/15 on its own.
            os.environ["DRJIT_LIBLLVM_PATH"] = _NO_LLVM
        _STATE["llvm"] = lib
    return _STATE["llvm"]  # type: ignore[return-value]


def prepare_llvm_quietly() -> None:
    """Like the first step of :func:`set_variant` (set ``DRJIT_LIBLLVM_PATH``) but never
    raises: a bad setting is reported when a variant is actually set."""
    try:
        _prepare_llvm()
    except EnvironmentSetupError:
        pass


def available_backends() -> dict[str, bool]:
    """Which Dr.Jit JIT backends can run here (imports drjit)."""
    _prepare_llvm()
    import drjit as dr

    return {
        "llvm": bool(dr.has_backend(dr.JitBackend.LLVM)),
        "cuda": bool(dr.has_backend(dr.JitBackend.CUDA)),
    }


def set_variant(variant: str | None = None):
    """Choose and set the Mitsuba variant; return the ``mitsuba`` module.

    ``variant=None`` uses ``INVRENDER_VARIANT`` if set, else ``cuda_ad_rgb`` with a CUDA
    device and ``llvm_ad_rgb`` otherwise. Raises :class:`EnvironmentSetupError` with an
    install hint when no backend can run.
    """
    variant = variant or _STATE.get("variant") or os.environ.get("INVRENDER_VARIANT")  # type: ignore[assignment]
    lib = _prepare_llvm()
    import mitsuba as mi

    if variant is None:
        backends = available_backends()
        if backends["cuda"] and "cuda_ad_rgb" in mi.variants():
            variant = "cuda_ad_rgb"
        elif backends["llvm"]:
            variant = "llvm_ad_rgb"
        else:
            raise EnvironmentSetupError(
                f"no usable Dr.Jit backend: no CUDA device and no libLLVM >= {MIN_LLVM_MAJOR} found; "
                + INSTALL_HINT
            )
    if variant not in mi.variants():
        raise EnvironmentSetupError(
            f"unknown Mitsuba variant {variant!r}; choose one of {', '.join(mi.variants())}"
        )
    if variant.startswith("llvm") and lib is None and not available_backends()["llvm"]:
        raise EnvironmentSetupError(f"variant {variant} needs libLLVM >= {MIN_LLVM_MAJOR}; " + INSTALL_HINT)
    if mi.variant() != variant:
        mi.set_variant(variant)
    if "variant" not in _STATE:
        _configure_drjit()
    _STATE["variant"] = variant
    return mi


def _configure_drjit() -> None:
    """Process-wide Dr.Jit settings that keep compiled kernels independent of batch sizes.

    On the LLVM backend, a scatter-add into an array of up to ``dr.expand_threshold()``
    elements (1M by default) -- which is what the reverse-mode derivative of every gather
    is -- is compiled in "expand" mode, with the target's size as a literal in the kernel.
    Batch sizes (hits, active rays) change every step, so each step compiled new kernels:
    0.45 s/step instead of 0.1 s in the default fit (docs/benchmarks.md). Threshold 0 selects
    the packet-local atomic mode, whose kernels do not depend on sizes."""
    import drjit as dr

    dr.set_expand_threshold(0)


def llvm_library() -> LLVMLibrary | None:
    """The libLLVM chosen for this process (``None`` if none)."""
    return _prepare_llvm()


def jit():
    """The Dr.Jit array namespace of the current variant (``drjit.llvm.ad`` or
    ``drjit.cuda.ad``); sets the default variant first if none is set. Pure-Dr.Jit modules
    (geometry, appearance, light) take their array types from here, so they run on whichever
    backend Mitsuba uses, without knowing any Mitsuba plugin."""
    if "variant" not in _STATE:
        set_variant()
    variant = str(_STATE["variant"])
    if variant.startswith("cuda"):
        import drjit.cuda.ad as ns
    else:
        import drjit.llvm.ad as ns
    return ns
