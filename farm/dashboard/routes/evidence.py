"""``/evidence/<job id>.jpg``: a ground-truth suspect's worst frame with the evidence
drawn over it (:mod:`farm.dashboard.evidence`).

Read-only, so it needs no token, like ``/files/``. Nothing in the request names a file:
the job id is only looked up in the ledger, the folder is the job's video folder under
the run's output root (:meth:`Dashboard.video_dir`), and only when the video there is
the job's own (:meth:`Dashboard.own_video`: not another run's of the same name), and
the frame is a number that must be one of the video's frames (its labels say which).
From a folder root both
files must resolve inside the root; from an object store only a complete video's
published files are read (as ``/files/`` does).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import APIRouter, HTTPException
from fastapi.responses import Response

from farm.compositing import FRAME_NAME
from farm.dashboard.evidence import NoEvidence, draw_evidence, encode_jpeg
from farm.dashboard.files import Forbidden, inside_root
from farm.dashboard.state import Dashboard, DashboardDep
from farm.errors import DataError
from farm.labels.labels_file import LABELS_FILE, VideoLabels, parse_labels, read_labels
from farm.scheduler.ledger import JobRecord
from farm.storage.layout import VideoKey
from farm.storage.roots import OutputRoot, StorageError

router = APIRouter()


def _decode(data: bytes, what: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise NoEvidence(f"{what} is not a readable image")
    return image


def _from_folder(dash: Dashboard, rec: JobRecord) -> tuple[VideoLabels, Any]:
    """The labels, and a reader of one frame, from the video's folder under the root."""
    root = dash.root(rec.run)
    folder = dash.video_dir(rec)
    inside_root(root, folder / LABELS_FILE)  # refuses a link out of the root
    labels = read_labels(folder)
    if labels is None:
        raise FileNotFoundError(LABELS_FILE)

    def frame(name: str) -> np.ndarray:
        return _decode(inside_root(root, folder / name).read_bytes(), name)

    return labels, frame


def _from_store(store: OutputRoot, rec: JobRecord) -> tuple[VideoLabels, Any]:
    """The same from an object store: only files the video's manifest lists."""
    key = VideoKey(rec.split, rec.sequence, rec.video)
    rel = f"{key.rel}/{LABELS_FILE}"
    labels = parse_labels(store.read_published(rel), Path(rel))

    def frame(name: str) -> np.ndarray:
        return _decode(store.read_published(f"{key.rel}/{name}"), name)

    return labels, frame


@router.get("/evidence/{job_id:path}.jpg")
def evidence(dash: DashboardDep, job_id: str, frame: int | None = None) -> Response:
    """The evidence on ``frame`` (default: the check's worst frame) as a JPEG."""
    rec = dash.ledger.job(job_id)
    if rec is None:
        raise HTTPException(404, f"no job {job_id!r}")
    if frame is None:
        check = rec.ground_truth
        if check is None or not check.worst_frames:
            raise HTTPException(404, "the video has no ground-truth check with a worst frame")
        frame = check.worst_frames[0]
    try:
        if not dash.own_video(rec):  # not another run's video of the same name
            raise NoEvidence("the job has no video of its own under the output root")
        store = dash.object_store(rec.run)
        labels, read_frame = _from_folder(dash, rec) if store is None else _from_store(store, rec)
        if frame not in labels.frames:  # checked before a file name is made of it
            raise NoEvidence(f"frame {frame} is not one of the video's frames")
        image = read_frame(FRAME_NAME.format(frame=frame))
        jpeg = encode_jpeg(draw_evidence(image, labels, rec.subject, frame))
    except Forbidden as exc:
        raise HTTPException(403, f"refused: {exc}") from None
    except (FileNotFoundError, NotADirectoryError, ValueError):
        raise HTTPException(404, "the video's frame or labels are not there") from None
    except NoEvidence as exc:
        raise HTTPException(404, str(exc)) from None
    except DataError as exc:
        raise HTTPException(422, f"the video's labels cannot be read: {exc}") from None
    except StorageError as exc:
        raise HTTPException(503, f"the output root cannot be read: {exc}") from None
    headers = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}
    return Response(jpeg, media_type="image/jpeg", headers=headers)
