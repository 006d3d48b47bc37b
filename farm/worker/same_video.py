"""Is a video this job's? Two renders are the same video when their specs agree on
everything but what differs between attempts of one job; a video's manifest in the
output root says which spec made it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from farm.contract import DeviceSettings, JobResult, JobSpec
from farm.errors import DataError
from farm.storage.layout import VideoKey
from farm.storage.paths import cloth_track_rel
from farm.storage.roots import OutputRoot


def canonical_digest(spec: JobSpec) -> str:
    """The spec's digest without what differs between attempts of one job (the work
    directory, the device, and where the attempt's Blender found the cloth track: a
    manifest records the local copy an object-store render read, the ledger the track's
    name in the root): two renders with equal canonical digests are the same video.
    The track itself is the video's simulation, named by the spec's other fields, and
    a combined job (no track) keeps the digest it always had."""
    update: dict[str, Any] = {"output_dir": Path("/"), "device": DeviceSettings()}
    if spec.cloth_track is not None:
        update["cloth_track"] = Path(cloth_track_rel(spec.run, spec.split, spec.track_name))
    return spec.model_copy(update=update).digest()


def already_promoted(root: OutputRoot, key: VideoKey, planned: JobSpec) -> JobResult | None:
    """The result recorded in the video's manifest, if it is this job's video (the
    manifest decides, never the presence of files: on an object store, files
    without a manifest are an interrupted upload)."""
    try:
        manifest = root.read_manifest(key)
    except DataError:
        return None
    if manifest is None or canonical_digest(manifest.spec) != canonical_digest(planned):
        return None
    return manifest.result
