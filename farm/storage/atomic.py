"""Write a file so that a reader never sees it half-written: a temporary name beside
it, then one rename (atomic on one filesystem). A crash or a full disk leaves the old
file, or none, plus a hidden ``.<name>.tmp`` that the next write replaces."""

from __future__ import annotations

from pathlib import Path


def temporary_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


def atomic_write(path: Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    tmp.write_bytes(data)
    tmp.replace(path)
    return path
