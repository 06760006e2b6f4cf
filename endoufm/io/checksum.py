"""SHA-256 of files (the shipped stand-ins' manifests, docs/standin.md)."""

from __future__ import annotations

import hashlib

__all__ = ["sha256_of"]


def sha256_of(path: str) -> str:
    """Hex SHA-256 of the bytes of the file ``path``."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
