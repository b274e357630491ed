"""The package's one error family.

Every exception that dbenet raises on purpose derives from :class:`DbenetError`. Bad input
(a file, a message, a parameter, a checkpoint, a bag that cannot be used) raises a subclass of
:class:`InputError`, which is also a :class:`ValueError`; entry points catch ``DbenetError``
once and exit with code 2 for an ``InputError``. Anything else is a bug and keeps its traceback.
The two classes are defined in :mod:`msg_tools.errors`, the layer below, so that msg_tools raises
them without importing dbenet_core; this module adds the exit codes.
"""

from __future__ import annotations

import sys

from msg_tools.errors import DbenetError, InputError

__all__ = ["EXIT_BAD_INPUT", "EXIT_REJECTED", "DbenetError", "InputError", "report_input_error"]

EXIT_REJECTED = 1
EXIT_BAD_INPUT = 2


def report_input_error(program: str, error: Exception) -> int:
    """Print ``<program>: error: <message>`` as one line on stderr and return :data:`EXIT_BAD_INPUT`:
    what an entry point does with the one :class:`InputError` it catches."""
    print(f"{program}: error: {error}", file=sys.stderr)
    return EXIT_BAD_INPUT
