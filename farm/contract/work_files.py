"""The files of a job's work dir that the worker and the Blender process both name."""

from __future__ import annotations

RESULT_FILE = "result.json"
SPEC_FILE = "job.json"
#: Blender writes one RGBA render per output frame: ``render_<frame:05d>.png``.
RENDER_PATTERN = "render_{frame:05d}.png"
SILHOUETTE_PATTERN = "silhouette_{frame:05d}.png"
NO_HOLDOUT_PATTERN = "noholdout_{frame:05d}.png"
