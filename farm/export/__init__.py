"""Export as a drop-in replacement for 3DPW in HybrIK, with occlusion labels.

:func:`export` (:mod:`farm.export.writer`) turns a farm output root into the paper's
layout with COCO-style annotations per split; :func:`export_demo` is the demo's last
step. Annotations come from the sequence files (:class:`ComputedSource`) or the
user's HybrIK JSON (:class:`HybrikJsonSource`); exclusions from the ledger
(:class:`LedgerExclusions`) or a JSON file (:class:`JsonExclusions`).
"""

from pathlib import Path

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
from farm.labels.ground_truth import Dataset

__all__ = [
    "ComputedSource",
    "Dataset",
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
    """The demo's export: annotations computed from the sample, statistics printed."""
    from farm.export.stats import print_export_report

    report = export(farm_out, out, ComputedSource(Dataset()))
    if console is not None:
        print_export_report(report, console)
    return Path(out)
