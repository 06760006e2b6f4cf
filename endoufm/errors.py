"""User-facing error types: one base class, so every CLI prints them as one ``error: ...`` line.

An ``EndoUFMError`` is an expected error of the user's input or environment (a bad option, a missing or
corrupt file, a full disk); its message names the file, split line or option and what was expected.
Anything else is a bug and keeps its traceback. ``endoufm.cli.run_cli`` turns the former into
``error: <message>`` and exit code 1 (``--debug`` or ``ENDOUFM_DEBUG=1`` shows the traceback too).

This module must stay import-light (no torch): the CLI wrapper imports it before parsing options.
"""

from __future__ import annotations

import errno

__all__ = ["EndoUFMError", "CheckpointError", "CheckpointNotFoundError", "InputNotFoundError", "DiskFullError",
           "NonFiniteError", "Interrupted", "disk_error"]


class EndoUFMError(Exception):
    """Base of every expected, user-facing EndoUFM error (the message says what to fix)."""


class CheckpointError(EndoUFMError, RuntimeError):
    """A checkpoint or ``opts.json`` is missing, truncated, not one of ours, or holds non-finite tensors."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """A checkpoint file or weights folder does not exist."""


class InputNotFoundError(EndoUFMError, FileNotFoundError):
    """An input file or folder named by an option does not exist."""


class DiskFullError(EndoUFMError, OSError):
    """A file could not be written because the disk (or the file-size limit) is full."""


class NonFiniteError(EndoUFMError, RuntimeError):
    """A tensor, loss, image or metric that must be finite is NaN or infinite."""


class Interrupted(EndoUFMError):
    """Training stopped on a signal (SIGTERM from a scheduler, SIGINT from Ctrl-C) after saving its state: not an
    error. ``run_cli`` prints the message alone (no ``error:``) and exits with ``exit_code`` (128 + the signal
    number: 143 for SIGTERM, 130 for SIGINT, as a shell reports a process the signal ended)."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = int(exit_code)


_FULL_ERRNOS = {errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC)}


def disk_error(path: str, exc: BaseException) -> EndoUFMError:
    """An ``EndoUFMError`` naming ``path`` for a failed write: ``DiskFullError`` when the cause is a full disk
    (ENOSPC, EFBIG of a file-size limit, a quota, or torch's ``unexpected pos`` of a short write)."""
    if isinstance(exc, EndoUFMError):  # already names its file
        return exc
    text = str(exc)
    full = (isinstance(exc, OSError) and exc.errno in _FULL_ERRNOS) or any(
        s in text for s in ("unexpected pos", "No space left", "File too large", "file write failed"))
    if full:
        return DiskFullError(f"could not write {path}: the disk is full (or the file-size limit was reached); "
                             "free space and rerun (earlier files were left as they were)")
    return EndoUFMError(f"could not write {path}: {exc}")
