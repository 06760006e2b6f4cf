"""SHA-256 of files (the shipped stand-ins' manifests, docs/standin.md; a split folder's fingerprint)."""

from __future__ import annotations

import hashlib
from typing import BinaryIO

__all__ = ["sha256_of", "sha256_of_stream"]


def sha256_of_stream(f: BinaryIO) -> str:
    """Hex SHA-256 of what is left to read from the binary file object ``f``, read in 1 MiB chunks."""
    h = hashlib.sha256()
    for chunk in iter(lambda: f.read(1 << 20), b""):
        h.update(chunk)
    return h.hexdigest()


def sha256_of(path: str) -> str:
    """Hex SHA-256 of the bytes of the file ``path``."""
    with open(path, "rb") as f:
        return sha256_of_stream(f)
