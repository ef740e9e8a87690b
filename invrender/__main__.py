"""``python -m invrender`` = the ``invrender`` command."""

from .cli import entry

entry()
