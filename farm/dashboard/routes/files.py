"""``/files/<run>/<path>``: previews, frames and logs out of the run's output root.

What may be served is decided by :mod:`farm.dashboard.files` (by name, and inside a
folder root with every symlink resolved); this module only answers. From an
object-store root only published objects are read -- those of complete videos and
uploaded logs -- so a half-written video is a 404, not a broken picture. Logs are sent
as plain text and nothing is sniffed, so a log cannot be turned into a page.
"""

from __future__ import annotations

import mimetypes
from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, Response

from farm.dashboard.files import Forbidden, check_served, resolve_inside
from farm.dashboard.state import DashboardDep
from farm.storage.roots import OutputRoot, StorageError

router = APIRouter()


@router.get("/files/{run}/{path:path}")
def files(dash: DashboardDep, run: str, path: str) -> Any:
    if run in (".", "..") or "\x00" in run:
        raise HTTPException(403, "refused: '..' in path")
    headers = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}
    store = dash.object_store(run)
    if store is not None:
        return _object_file(store, path, headers)
    root = dash.root(run)
    try:
        full = resolve_inside(root, path)
    except Forbidden as exc:
        raise HTTPException(403, f"refused: {exc}") from None
    except (FileNotFoundError, NotADirectoryError):
        raise HTTPException(404, "no such file") from None
    media = "text/plain; charset=utf-8" if full.suffix in (".log", ".txt") else None
    return FileResponse(full, headers=headers, media_type=media)


def _object_file(store: OutputRoot, path: str, headers: dict[str, str]) -> Response:
    try:
        rel = check_served(path)
        data = store.read_published(rel.as_posix())
    except Forbidden as exc:
        raise HTTPException(403, f"refused: {exc}") from None
    except (FileNotFoundError, ValueError):
        raise HTTPException(404, "no such file (or not part of a complete video)") from None
    except StorageError as exc:
        raise HTTPException(503, f"the output root cannot be read: {exc}") from None
    if rel.suffix in (".log", ".txt"):
        media = "text/plain; charset=utf-8"
    else:
        media = mimetypes.guess_type(rel.name)[0] or "application/octet-stream"
    return Response(data, headers=headers, media_type=media)
