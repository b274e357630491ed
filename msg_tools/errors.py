"""The root of the package's error family, here so that msg_tools needs nothing from dbenet_core.

Every exception that dbenet raises on purpose derives from :class:`DbenetError`; bad input derives
from :class:`InputError`, also a :class:`ValueError`. :mod:`dbenet_core.errors` gives the same two
classes with the entry points' exit codes.
"""

from __future__ import annotations


class DbenetError(Exception):
    """Base of every error that dbenet raises deliberately."""


class InputError(DbenetError, ValueError):
    """The input (file, message, parameter, checkpoint, bag) cannot be used; the message says why."""
