"""Serving previews, frames and logs from a run's output root, and nothing else.

Paths come from the URL, i.e. from anyone: a path is refused (403) if it is absolute,
has a ``..`` part or a NUL byte, or if, with every symlink resolved, it lands outside
the output root. Inside the root only what review needs is served: image files, the
video manifests and the Blender logs; the farm's own folder holds the embedded Redis
(its data and its password in ``redis.json``), so of ``.farm/`` only ``logs/`` and
``work/`` (live renders) are reachable. The rules hold for the name asked for *and*
for the file it resolves to: anyone who can write to a shared output root could plant a
``frame.json`` link to ``.farm/redis/appendonly.aof``. A name the filesystem cannot
look up (too long, a symlink loop) is simply not there (404), never a server error.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

from farm.storage.paths import FARM_DIR, LOGS_DIR, WORK_DIR

ALLOWED_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".json", ".log", ".txt"})
FARM_SUBDIRS = frozenset({LOGS_DIR, WORK_DIR})


class Forbidden(Exception):
    """The path is not one the dashboard serves."""


def check_served(rel: str) -> PurePosixPath:
    """``rel`` if it is a path the dashboard serves (by its name alone); else Forbidden.
    Used as it is for an object-store output root, where nothing can be a symlink."""
    if "\x00" in rel or "\\" in rel:
        raise Forbidden("bad characters in path")
    p = PurePosixPath(rel)
    if p.is_absolute() or rel.startswith("/"):
        raise Forbidden("absolute path")
    if any(part == ".." for part in p.parts):
        raise Forbidden("'..' in path")
    if not p.parts:
        raise Forbidden("empty path")
    if p.parts[0] == FARM_DIR and (len(p.parts) < 2 or p.parts[1] not in FARM_SUBDIRS):
        raise Forbidden("the farm's own files are not served")
    if p.suffix.lower() not in ALLOWED_SUFFIXES:
        raise Forbidden(f"files of type {p.suffix or '(none)'!r} are not served")
    return p


def resolve_inside(root: Path, rel: str) -> Path:
    """The file ``rel`` under ``root``; raises Forbidden or FileNotFoundError."""
    p = check_served(rel)
    base = Path(root).resolve(strict=True)
    try:
        full = (base / p).resolve(strict=True)  # follows every symlink
    except (OSError, RuntimeError) as exc:  # missing, ENAMETOOLONG, ELOOP (RuntimeError < 3.13)
        raise FileNotFoundError(rel) from exc
    if not full.is_relative_to(base):
        raise Forbidden("path leaves the output root")
    if full != base / p:
        check_served(full.relative_to(base).as_posix())  # the link's target obeys the rules too
    if not full.is_file():
        raise FileNotFoundError(rel)
    return full


def inside_root(root: Path, path: Path) -> Path:
    """``path`` with every symlink resolved, if it is a file inside ``root``; else
    Forbidden (outside) or FileNotFoundError. For files the server reads itself rather
    than serves by name (a video's ``labels.npz``, read to draw the evidence image)."""
    base = Path(root).resolve(strict=True)
    full = Path(path).resolve(strict=True)
    if not full.is_relative_to(base):
        raise Forbidden("path leaves the output root")
    if not full.is_file():
        raise FileNotFoundError(path)
    return full


def relative_url_path(root: Path, path: Path) -> str | None:
    """``path`` relative to ``root`` (POSIX), or None when it is not inside it."""
    try:
        return Path(path).resolve().relative_to(Path(root).resolve()).as_posix()
    except (ValueError, OSError):
        return None
