"""Evaluation of pose estimators on an export: PA-MPJPE, as in the paper's Table I.

``farm eval PREDICTIONS... --gt EXPORT_DIR`` reads each predictions file
(:mod:`farm.evaluate.predictions` documents the format), matches it to the export's
annotations by id (:mod:`farm.evaluate.ground_truth`), aligns every pose by
Procrustes (:mod:`farm.evaluate.pa_mpjpe`), aggregates by subject and joint
occlusion (:mod:`farm.evaluate.scores`) and prints the table
(:mod:`farm.evaluate.report`).
"""

from farm.evaluate.ground_truth import GroundTruth, load_ground_truth
from farm.evaluate.pa_mpjpe import (
    H36M_TO_LSP14,
    pa_joint_errors,
    pa_mpjpe_mm,
    procrustes_align,
)
from farm.evaluate.predictions import Predictions, load_predictions, write_predictions
from farm.evaluate.scores import ModelScores, SetScores, score
from farm.export.layout import annotation_file

__all__ = [
    "H36M_TO_LSP14",
    "GroundTruth",
    "ModelScores",
    "Predictions",
    "SetScores",
    "annotation_file",
    "load_ground_truth",
    "load_predictions",
    "pa_joint_errors",
    "pa_mpjpe_mm",
    "procrustes_align",
    "score",
    "write_predictions",
]
