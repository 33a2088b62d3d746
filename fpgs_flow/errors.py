"""The project's own exception types, with no dependencies (the engine and
every science package may import this module).

The command line turns exactly these (and OSError) into one line for the
user; anything else is a bug and keeps its traceback. Raise
:class:`UserInputError` for a problem the user caused and can fix (a bad
file, value or name); its message names the file, field or value and what
is allowed. It stays a ValueError so that ``except ValueError`` callers keep
working."""

from __future__ import annotations


class FpgsFlowError(Exception):
    """Base of every error fpgs-flow raises on purpose for the user to act on."""


class UserInputError(FpgsFlowError, ValueError):
    """Bad input: a file, value, option or name the user supplied."""


class UnknownNameError(UserInputError, KeyError):
    """A name the user gave (a frame id, a stage, a weight) that is not there;
    also a KeyError for the callers that look names up with ``except KeyError``."""

    def __str__(self) -> str:  # KeyError quotes its message; this one is a sentence
        return Exception.__str__(self)
