"""Building the per-module config dataclasses from plain dicts (TOML scene files, a run's
``config.json``), with errors that name the bad key and list the valid ones."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .errors import InvRenderError


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside *path*; rename it onto *path* only on success, so that an
    interrupted write leaves the old file or none. The file gets the mode a plain ``open``
    would give it (``0o666`` less the umask), not ``mkstemp``'s owner-only one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def finite_or_none(x):
    """*x* (JSON-like) with every NaN or infinite float replaced by None: ``json`` writes them
    as ``NaN`` / ``Infinity``, which are not JSON (a browser's ``JSON.parse`` rejects the file)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    return x


def write_json(path: str | os.PathLike, obj, **kwargs) -> None:
    """Write *obj* as strict JSON (NaN and infinities as null; ``indent=1`` unless given) to
    *path* atomically (:func:`atomic_path`)."""
    text = json.dumps(finite_or_none(obj), **{"indent": 1, **kwargs, "allow_nan": False})
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def read_json(path: str | os.PathLike) -> dict:
    """The JSON in *path*; a missing or unreadable file is an :class:`InvRenderError` naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InvRenderError(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InvRenderError(f"{path}: unreadable JSON ({e}); the write was cut short or the file was edited: "
                             f"restore it, or start the run again in a new --out") from None


def dataclass_from_dict(cls, data: dict, where: str, error: type[InvRenderError] = InvRenderError):
    """``cls(**data)`` after checking it: unknown keys are errors; a field whose default is a
    number must get a number (ints must be integral; floats are converted); a list given for
    a tuple-valued field becomes a tuple. *where* names the source in messages."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise error(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(names)}")
    defaults = cls()
    kwargs = {}
    for key, value in data.items():
        default = getattr(defaults, key)
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise error(f"{where}.{key}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise error(f"{where}.{key}: expected a finite number, got {value!r}")
            if isinstance(default, int):
                if value != int(value):
                    raise error(f"{where}.{key}: expected an integer, got {value!r}")
                value = int(value)
            else:
                value = float(value)
        elif isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def git_hash() -> str | None:
    """The package checkout's git commit (``-dirty`` when tracked files are modified), or
    ``None`` outside a git checkout; written into run directories and capture metadata."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    h = head.stdout.strip()
    return (h + ("-dirty" if dirty.stdout.strip() else "")) if h else None
