"""Export as a drop-in replacement for 3DPW in HybrIK, with occlusion labels.

:func:`export` (:mod:`farm.export.writer`) turns a farm output root into the paper's
layout with COCO-style annotations per split; :func:`export_demo` is the demo's last
step. Annotations come from the sequence files (:class:`ComputedSource`) or the
user's HybrIK JSON (:class:`HybrikJsonSource`); exclusions from the ledger
(:class:`LedgerExclusions`) or a JSON file (:class:`JsonExclusions`).
"""

# No ``from __future__ import annotations`` here: it would bind the name
# ``annotations`` in this package, hiding the submodule farm.export.annotations.
import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from farm.export.computed_source import ComputedSource
    from farm.export.exclusions import (
        ExclusionSource,
        JsonExclusions,
        LedgerExclusions,
        NoExclusions,
        Verdict,
        write_exclusions,
    )
    from farm.export.hybrik_source import HybrikJsonSource
    from farm.export.options import ExportOptions
    from farm.export.writer import ExportReport, export
    from farm.labels.ground_truth import GroundTruthInputs

#: Where each public name lives. They are imported on first use (PEP 562), not with the
#: package: ``farm eval`` imports :mod:`farm.export.layout` for the export's file names,
#: which runs this file first, and the annotation sources import torch (seconds).
_LAZY = {
    "ComputedSource": "farm.export.computed_source",
    "ExclusionSource": "farm.export.exclusions",
    "JsonExclusions": "farm.export.exclusions",
    "LedgerExclusions": "farm.export.exclusions",
    "NoExclusions": "farm.export.exclusions",
    "Verdict": "farm.export.exclusions",
    "write_exclusions": "farm.export.exclusions",
    "HybrikJsonSource": "farm.export.hybrik_source",
    "ExportOptions": "farm.export.options",
    "ExportReport": "farm.export.writer",
    "export": "farm.export.writer",
    "GroundTruthInputs": "farm.labels.ground_truth",
}

__all__ = [
    "ComputedSource",
    "GroundTruthInputs",
    "ExclusionSource",
    "ExportOptions",
    "ExportReport",
    "HybrikJsonSource",
    "JsonExclusions",
    "LedgerExclusions",
    "NoExclusions",
    "Verdict",
    "export",
    "export_demo",
    "write_exclusions",
]


def export_demo(farm_out: Path, out: Path, *, console=None) -> Path:  # noqa: ANN001 - rich Console
    """The demo's export: annotations computed from the sample, with the COCO keypoints
    for 2D models beside HybrIK's files, statistics printed."""
    from farm.export.computed_source import ComputedSource
    from farm.export.options import ExportOptions
    from farm.export.stats import print_export_report
    from farm.export.writer import export
    from farm.labels.ground_truth import GroundTruthInputs

    options = ExportOptions(coco_keypoints=True)
    report = export(farm_out, out, ComputedSource(GroundTruthInputs()), options=options)
    if console is not None:
        print_export_report(report, console)
    return Path(out)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once: later look-ups do not come here
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
