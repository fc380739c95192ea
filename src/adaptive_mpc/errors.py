"""One error hierarchy for the project: the CLI turns these (and only these) into one-line messages.

Anything else that escapes is a bug and keeps its traceback. Each error also derives from the
built-in it refines (``ValueError`` for bad input, ``RuntimeError`` for a state that forbids the
operation), so callers that catch those keep working.
"""

from __future__ import annotations


class AdaptiveMPCError(Exception):
    """Base of every error the project raises on purpose; the message says what and where.

    Catch this one to handle every refusal of the library (as the command line does); its
    subclasses also derive from ``ValueError`` (``InputError``: bad input, refused before any
    work) or ``RuntimeError`` (``StateError``: a state that forbids the operation).

    Args:
        *args: the message, one string.
    """


class InputError(AdaptiveMPCError, ValueError):
    """Bad input: a file, a setting or a value that is refused before any work is done."""


class ConfigError(InputError):
    """A run's settings that cannot work together (budgets, batch sizes, paths, names)."""


class StateError(AdaptiveMPCError, RuntimeError):
    """Something outside the input forbids the operation (a held lock, an unreachable cluster)."""
