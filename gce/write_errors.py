"""Failed writes as user errors: a read-only file system, a full disk, no permission.

An ``OSError`` while gce writes where the recipe or the command line points (``paths.runs``,
the artifact store) is not a bug: :func:`write_failure` turns it into a
:class:`~gce.errors.UserError` that names the folder, the reason and what to do, instead of a
traceback (docs/robustness.md, "Input errors"). Whether a verb may write its ``--out`` at all
is the rule of :mod:`gce.commands.outputs`.
"""

from __future__ import annotations

import errno
from pathlib import Path

from gce.errors import UserError

__all__ = ["WRITE_ERRNOS", "write_failure"]

WRITE_ERRNOS = frozenset(
    code
    for code in (
        errno.EROFS,
        errno.ENOSPC,
        errno.EACCES,
        errno.EPERM,
        getattr(errno, "EDQUOT", None),
        errno.EFBIG,
        errno.ENOTDIR,
        errno.EISDIR,
    )
    if code is not None
)
"""``errno`` values of a write that fails because of where it writes, not because of gce."""

_ADVICE = {
    errno.EROFS: "the file system is read-only",
    errno.ENOSPC: "the disk is full",
    getattr(errno, "EDQUOT", -1): "the disk quota is exhausted",
    errno.EFBIG: "the file is larger than this file system allows",
    errno.EACCES: "permission denied",
    errno.EPERM: "the operation is not permitted",
}


def write_failure(error: OSError, folder: Path, what: str, fix: str = "") -> UserError:
    """Turn a failed write under ``folder`` into a user error naming the folder and the fix.

    Args:
        error: The ``OSError`` raised by the write.
        folder: The folder the user chose (e.g. the runs folder), named in the message.
        what: What gce was doing (``"write the run directory"``).
        fix: How to choose another place (default: free space or pick a writable folder).
    """
    reason = _ADVICE.get(error.errno or -1, error.strerror or str(error))
    name = errno.errorcode.get(error.errno or -1, "")
    file = f" ({error.filename})" if error.filename else ""
    if not fix:
        fix = (
            "Free space there and rerun"
            if error.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", -1))
            else "Choose a folder you can write to"
        )
    return UserError(
        f"cannot {what} in {folder}{file}: {reason}{f' ({name})' if name else ''}. {fix}."
    )
