"""libLLVM discovery and variant choice."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from invrender.errors import EnvironmentSetupError
from invrender.variant import find_libllvm, llvm_major_from_name, pick_library


@pytest.mark.parametrize("name,major", [
    ("libLLVM-19.so.1", 19), ("libLLVM-14.so", 14), ("libLLVM.so.23.1", 23), ("libLLVM-15.0.6.so.1", 15),
    ("libLLVM.so", None), ("libfoo.so", None),
])
def test_major_from_name(name, major):
    assert llvm_major_from_name(name) == major


def test_discovery_order(tmp_path):
    sysdir, wheel = tmp_path / "sys", tmp_path / "venv" / "lib"
    sysdir.mkdir()
    wheel.mkdir(parents=True)
    old = [sysdir / "libLLVM-14.so.1", sysdir / "libLLVM-15.so.1"]
    for p in old:
        p.touch()
    (wheel / "libLLVM.so.23.1").touch()
    # only 14/15 on the system: the wheel's copy wins
    lib = find_libllvm(environ={}, system_candidates=old, prefixes=[str(tmp_path / "venv")])
    assert lib.source == "wheel" and lib.major == 23
    # a good system one is preferred over the wheel
    good = sysdir / "libLLVM-19.so.1"
    good.touch()
    lib = find_libllvm(environ={}, system_candidates=old + [good], prefixes=[str(tmp_path / "venv")])
    assert lib.source == "system" and lib.major == 19
    # the environment variable beats both
    lib = find_libllvm(environ={"DRJIT_LIBLLVM_PATH": str(old[0])}, system_candidates=[good], prefixes=[])
    assert lib.source == "env" and lib.path == old[0].resolve()
    # nothing usable
    assert find_libllvm(environ={}, system_candidates=old, prefixes=[str(tmp_path / "empty")]) is None
    # a symlink without version resolves through its target
    link = sysdir / "libLLVM.so"
    link.symlink_to(good)
    assert pick_library([link], "system").major == 19


def test_bad_env_path_is_reported(tmp_path):
    with pytest.raises(EnvironmentSetupError, match="DRJIT_LIBLLVM_PATH=.*does not exist"):
        find_libllvm(environ={"DRJIT_LIBLLVM_PATH": str(tmp_path / "nope.so")})


def test_no_llvm_message_says_what_to_install(tmp_path):
    """In a process where no libLLVM >= 16 can be found and there is no CUDA, setting the
    variant fails with the install hint (not a crash inside Dr.Jit)."""
    code = (
        "import invrender.variant as v\n"
        "v.find_libllvm = lambda *a, **k: None\n"
        "from invrender.errors import EnvironmentSetupError\n"
        "try:\n"
        "    v.set_variant()\n"
        "    print('no error')\n"
        "except EnvironmentSetupError as e:\n"
        "    print('ERR', e)\n"
    )
    env = {k: val for k, val in os.environ.items() if k not in ("DRJIT_LIBLLVM_PATH", "INVRENDER_VARIANT")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    text = out.stdout + out.stderr

    if "no error" in text:  # a CUDA device made the choice possible
        pytest.skip("CUDA backend available")
    assert "ERR" in text and "invrender[llvm]" in text and "libllvm19" in text, text


def test_set_variant_picks_llvm_here():
    from invrender.variant import llvm_library, set_variant

    mi = set_variant()
    assert mi.variant() in ("llvm_ad_rgb", "cuda_ad_rgb")
    if mi.variant() == "llvm_ad_rgb":
        lib = llvm_library()
        assert lib is not None and (lib.major or 99) >= 16
    with pytest.raises(EnvironmentSetupError, match="unknown Mitsuba variant"):
        set_variant("llvm_ad_rgbx")
