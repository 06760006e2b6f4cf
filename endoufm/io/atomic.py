"""Atomic writes: the one helper every writer of the package uses, so a killed process or a full disk never
leaves a half-written output in place of a good one.

- ``atomic_write(path)``: a temporary sibling file (same extension, so OpenCV and NumPy pick the format by it)
  renamed onto ``path`` on success, removed on failure; write errors become ``errors.disk_error`` naming
  ``path``;
- ``write_text`` / ``write_json``: the common cases of it;
- ``atomic_folder(folder)``: the same for a whole folder (a ``weights_N`` checkpoint); the old folder is moved
  to ``folder.old`` between the two renames, and ``complete_folder`` finds the complete one after a kill
  between them.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from typing import Any, Optional

from ..errors import EndoUFMError, disk_error

__all__ = ["atomic_write", "write_text", "write_json", "atomic_folder", "complete_folder"]


class atomic_write:
    """``with atomic_write(path) as tmp:`` write ``tmp``; on success it replaces ``path`` (a rename), on any
    error ``tmp`` is removed and ``path`` is left as it was. Write failures become ``disk_error``."""

    def __init__(self, path: str) -> None:
        self.path = path
        folder = os.path.dirname(os.path.abspath(path))
        stem, ext = os.path.splitext(os.path.basename(path))  # the extension kept: cv2 / numpy go by it
        self.tmp = os.path.join(folder, f".{stem}.tmp-{os.getpid()}{ext}")

    def __enter__(self) -> str:
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            os.replace(self.tmp, self.path)
            return False
        try:
            os.remove(self.tmp)
        except OSError:
            pass
        if isinstance(exc, (OSError, RuntimeError)) and not isinstance(exc, EndoUFMError):
            raise disk_error(self.path, exc) from exc
        return False


def write_text(path: str, text: str, newline: Optional[str] = None) -> str:
    """Write ``text`` to ``path`` atomically (``newline`` as ``open``'s); returns ``path``."""
    with atomic_write(path) as tmp, open(tmp, "w", newline=newline) as f:
        f.write(text)
    return path


def write_json(path: str, data: Any, **dump_kwargs: Any) -> str:
    """``json.dump(data, **dump_kwargs)`` to ``path`` atomically; returns ``path``."""
    with atomic_write(path) as tmp, open(tmp, "w") as f:
        json.dump(data, f, **dump_kwargs)
    return path


class atomic_folder:
    """``with atomic_folder(folder) as tmp:`` fill the temporary sibling folder ``tmp``; on success it replaces
    ``folder``: the old one is renamed to ``folder.old``, ``tmp`` to ``folder``, then ``folder.old`` is
    removed. A kill between the two renames leaves only ``folder.old`` (complete): ``complete_folder``."""

    def __init__(self, folder: str) -> None:
        self.folder = folder

    def __enter__(self) -> str:
        parent = os.path.dirname(os.path.abspath(self.folder))
        os.makedirs(parent, exist_ok=True)
        self.tmp = tempfile.mkdtemp(prefix="." + os.path.basename(self.folder) + ".tmp-", dir=parent)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        old = self.folder + ".old"
        if os.path.exists(self.folder):
            if os.path.exists(old):
                shutil.rmtree(old)
            os.replace(self.folder, old)
        os.replace(self.tmp, self.folder)
        if os.path.exists(old):
            shutil.rmtree(old, ignore_errors=True)
        return False


def complete_folder(folder: str, required: str) -> Optional[str]:
    """``folder`` if it holds ``required``, else ``folder.old`` when an ``atomic_folder`` replacement was killed
    between its two renames (the previous complete folder), else ``None``."""
    for candidate in (folder, folder + ".old"):
        if os.path.isfile(os.path.join(candidate, required)):
            return candidate
    return None
