"""The CLI: thin commands over the library, one readable line on errors, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from invrender.cli import main


def test_doctor(capsys):
    assert main(["doctor", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["render_ok"] and abs(report["render_mean"] - 0.5) < 0.02
    assert report["mitsuba"].startswith("3.9") and report["drjit"].startswith("1.5")
    assert report["threads"] >= 1 and report["variant"] in ("llvm_ad_rgb", "cuda_ad_rgb")


def test_inspect_synthetic_capture(knot_capture, capsys):
    assert main(["inspect", str(knot_capture), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["format"] == "idr" and s["n_views"] == 8 and s["usable"]
    assert s["ground_truth"]["present"]
    assert main(["inspect", str(knot_capture)]) == 0
    assert "usable" in capsys.readouterr().out


def test_inspect_unusable_exits_nonzero(tmp_path, knot_capture, capsys):
    """A dataset that loads but cannot be fitted (one camera turned away) exits 1."""
    import shutil

    d = tmp_path / "bad"
    shutil.copytree(knot_capture, d)
    from invrender.data.viewset import decompose_projection

    cams = dict(np.load(d / "cameras.npz"))
    # rotate camera 0 by 180 degrees about its y axis, keeping its intrinsics (a bare flip of
    # world_mat's rows would also move its principal point out of the image, a load error)
    K = np.eye(4)
    K[:3, :3] = decompose_projection(cams["world_mat_0"])[0]
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])
    cams["world_mat_0"] = K @ flip @ np.linalg.inv(K) @ cams["world_mat_0"]
    np.savez(d / "cameras.npz", **cams)
    assert main(["inspect", str(d)]) == 1
    out = capsys.readouterr().out
    assert "usable       NO" in out and "view 0" in out


def test_errors_are_one_line(tmp_path):
    """Bad input: exit code 2 and a single line on stderr, no traceback."""
    (tmp_path / "image").mkdir()
    (tmp_path / "image" / "0000.png").write_bytes(b"not a png")
    out = subprocess.run([sys.executable, "-m", "invrender.cli", "inspect", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("invrender: error:"), out.stderr
    assert "Traceback" not in out.stderr


def test_synth_errors(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "scene file not found" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[object]\ntype = 'torus_knot'\ncolour = 3\n")
    assert main(["synth", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "unknown key(s) ['colour']" in capsys.readouterr().err
    assert main(["synth", "scenes/knot.toml", "--out", str(tmp_path / "o"), "--effect", "glare"]) == 2
    assert "unknown effect 'glare'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_effects_listing(capsys):
    from invrender.synthetic.effects import EFFECTS

    assert main(["effects"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in EFFECTS)


def test_usage_errors_exit_2_without_traceback(capsys):
    assert main(["inspect"]) == 2
    assert main(["no-such-command"]) == 2
    err = capsys.readouterr().err
    assert "Missing argument" in err and "No such command" in err and "Traceback" not in err
    # the views of a run are chosen when it starts; later stages read the ones it recorded
    assert main(["fit", "--out", "runs/none", "--stage", "material", "--split", "test"]) == 2
    assert "drop --split and --factor" in capsys.readouterr().err
    assert main(["fit", "scenes", "--out", "runs/none", "--split", "tset"]) == 2
    assert "[data] split = 'tset'" in capsys.readouterr().err
