"""Errors a user can act on.

AngieInputError carries one line: what was wrong with which input and what to do.
The command line prints it without a traceback and exits with status 2; the
Blender operator reports it and returns CANCELLED.
"""


class AngieInputError(Exception):
    """Bad input (file, option, model); the message names the input and the fix."""


class AngieCancelled(Exception):
    """The user cancelled a running job; nothing was replaced."""
