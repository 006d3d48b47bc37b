"""The output root's public names, in one place for its callers.

:func:`open_root` picks the backend for a path or a URL; the interface and the
location helpers live in :mod:`farm.storage.output_root`, the backends in
:mod:`farm.storage.local_root` (a filesystem) and :mod:`farm.storage.object_root`
(an object store).
"""

from __future__ import annotations

from pathlib import Path

from farm.errors import SettingsError, StorageError
from farm.settings import FarmSettings
from farm.storage.local_root import LocalRoot
from farm.storage.object_root import ObjectRoot
from farm.storage.output_root import (
    SUPPORTED_SCHEMES,
    OutputLocation,
    OutputRoot,
    Promotion,
    check_rel,
    normalize_location,
)

__all__ = [
    "SUPPORTED_SCHEMES",
    "LocalRoot",
    "ObjectRoot",
    "OutputLocation",
    "OutputRoot",
    "Promotion",
    "StorageError",
    "check_rel",
    "normalize_location",
    "open_root",
]


def open_root(location: str | Path, settings: FarmSettings | None = None) -> OutputRoot:
    """The output root at a path or an object-store URL (endpoint and credentials
    from ``settings``, default: the ``FARM_*`` environment)."""
    loc = normalize_location(location)
    if isinstance(loc, Path):
        return LocalRoot(loc)
    if not isinstance(loc, str):
        raise SettingsError(f"output root {location!r} is neither a path nor a URL")
    return ObjectRoot(loc, settings or FarmSettings())
