"""Errors a user can act on.

AngieInputError carries one line: what was wrong with which input and what to do.
The command line prints it without a traceback and exits with status 2; the
Blender operator reports it and returns CANCELLED.  Standard library only.
"""
import errno
import os


class AngieInputError(Exception):
    """Bad input (file, option, model); the message names the input and the fix."""


class AngieCancelled(Exception):
    """The user cancelled a running job; nothing was replaced."""


def one_line(text, limit: int | None = 400) -> str:
    """Any message as one line (whitespace runs folded), cut to `limit` characters."""
    text = " ".join(str(text).split())
    return text if limit is None or len(text) <= limit else text[: limit - 3] + "..."


def os_error_message(e: OSError, what: str, folder: str) -> str:
    """One line for an OSError hit while writing `what` in `folder`."""
    code = e.errno
    if code in (errno.ENOSPC, getattr(errno, "EDQUOT", -1)):
        return (f"disk full while writing {what} in '{folder}'; free space and run again; "
                "the previous result is untouched")
    if code in (errno.EACCES, errno.EPERM):
        return (f"no permission to write {what} in '{folder}'; choose an output folder you "
                "can write to; the previous result is untouched")
    if code == errno.EROFS:
        return (f"'{folder}' is on a read-only disk; choose an output folder on a writable "
                "disk; the previous result is untouched")
    if code in (errno.ENOTDIR, errno.EEXIST):
        return (f"cannot write {what} in '{folder}': a file is in the way of the folder; "
                "choose another output folder")
    why = e.strerror or str(e) or type(e).__name__
    return (f"cannot write {what} in '{folder}' ({why}); check the output folder and run "
            "again; the previous result is untouched")


def errno_from_text(text: str) -> int:
    t = text.lower()
    if "no space" in t or "disk full" in t or "quota" in t:
        return errno.ENOSPC
    if "permission" in t or "access" in t:
        return errno.EACCES
    if "read-only" in t:
        return errno.EROFS
    return errno.EIO


def input_file_size(path: str, what: str, choose: str, kind: str) -> int:
    """The size of an input file, or the one-line refusal when it is missing, a folder or
    unreadable: `what` names it ("model file"), `choose` is the fix for a wrong path
    ("choose the model file again"), `kind` what a folder should have been ("a picture file")."""
    if not os.path.exists(path):
        raise AngieInputError(f"{what} '{path}' does not exist; check the path or {choose}")
    if os.path.isdir(path):
        raise AngieInputError(f"{what} '{path}' is a folder; choose {kind}")
    try:
        return os.path.getsize(path)
    except OSError as e:
        raise AngieInputError(f"{what} '{path}' cannot be read ({e.strerror}); check its "
                              "permissions") from None
