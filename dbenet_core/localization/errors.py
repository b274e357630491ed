"""The error of a prior map that cannot be built, written, read or described (an :class:`InputError`:
the command line exits with code 2 and a one-line reason)."""

from __future__ import annotations

from dbenet_core.errors import InputError


class MapError(InputError):
    """A map input that cannot be used: a bag without usable clouds, poses that do not cover them,
    an output folder that cannot be written, a map file or cache that cannot be read."""
