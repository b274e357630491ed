"""The package's one error family.

Every exception that dbenet raises on purpose derives from :class:`DbenetError`. Bad input
(a file, a message, a parameter, a checkpoint, a bag that cannot be used) raises a subclass of
:class:`InputError`, which is also a :class:`ValueError`; entry points catch ``DbenetError``
once and exit with code 2 for an ``InputError``. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys


class DbenetError(Exception):
    """Base of every error that dbenet raises deliberately."""


class InputError(DbenetError, ValueError):
    """The input (file, message, parameter, checkpoint, bag) cannot be used; the message says why."""


EXIT_REJECTED = 1
EXIT_BAD_INPUT = 2


def report_input_error(program: str, error: Exception) -> int:
    """Print ``<program>: error: <message>`` as one line on stderr and return :data:`EXIT_BAD_INPUT`:
    what an entry point does with the one :class:`InputError` it catches."""
    print(f"{program}: error: {error}", file=sys.stderr)
    return EXIT_BAD_INPUT
