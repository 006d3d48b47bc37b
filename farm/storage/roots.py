"""The output root's public names, in one place for its callers.

:meth:`OutputRoot.open` picks the backend for a path or a URL; the interface and the
location helpers live in :mod:`farm.storage.output_root`, the backends in
:mod:`farm.storage.local_root` (a filesystem) and :mod:`farm.storage.object_root`
(an object store).
"""

from __future__ import annotations

from farm.errors import StorageError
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
]
