"""User-facing errors.

Every error raised for bad input or a bad environment is an :class:`InvRenderError`
(or a subclass). Its message says what is wrong and how to fix it, naming the file
or value; the CLI prints it as one line and exits non-zero.
"""


class InvRenderError(Exception):
    """An error the user can fix (bad input, missing dependency, bad option)."""


class DatasetError(InvRenderError):
    """A dataset on disk is missing files, inconsistent or unreadable."""


class EnvironmentSetupError(InvRenderError):
    """The Python environment cannot run Mitsuba/Dr.Jit (e.g. no usable libLLVM)."""


class SceneSpecError(InvRenderError):
    """A scene description (TOML) is invalid."""


class NoSurfaceHit(InvRenderError):
    """None of a batch of rays hits the SDF's surface (an empty or non-finite SDF, or no
    object in view); the fit says which and how to go on."""
