"""Is a video this job's? Two renders are the same video when their specs agree on
everything but what differs between attempts of one job; a video's manifest in the
output root says which spec made it.
"""

from __future__ import annotations

from farm.contract import DeviceSettings, JobResult, JobSpec
from farm.errors import DataError
from farm.storage.layout import VideoKey
from farm.storage.paths import spec_relative_to_roots
from farm.storage.roots import OutputRoot


def canonical_digest(spec: JobSpec) -> str:
    """The spec's digest without what differs between attempts of one job or between
    machines (the run's roots and the work folder, as a manifest records them:
    :func:`spec_relative_to_roots`; the device): two renders with equal canonical
    digests are the same video."""
    return spec_relative_to_roots(spec).model_copy(update={"device": DeviceSettings()}).digest()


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
