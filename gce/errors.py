"""Error types shared by every part of gce.

A :class:`UserError` is a problem the user can fix (a bad recipe, a missing file, an unknown
plugin name, malformed input data). The CLI prints its message without a traceback and exits
with code 2; any other exception is an internal error (exit code 1).
"""

from __future__ import annotations


class UserError(Exception):
    """A problem in the user's input: what is wrong, where, and how to fix it.

    Args:
        message: One paragraph that says what went wrong, where (file, key path, sample) and
            how to fix it.
    """


class RecipeError(UserError):
    """A recipe does not parse, compose or validate."""


class PluginError(UserError):
    """A plugin name is unknown, claimed twice, or its module fails to import."""


class DataError(UserError):
    """A dataset file or layout is missing or malformed."""


class NonFiniteLossError(UserError, FloatingPointError):
    """Training produced a NaN or infinite loss: the message names the step and the term."""
