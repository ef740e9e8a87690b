"""Building the per-module config dataclasses from plain dicts (TOML scene files, a run's
``config.json``), with errors that name the bad key and list the valid ones."""

from __future__ import annotations

import dataclasses
import subprocess
from pathlib import Path

from .errors import InvRenderError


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
