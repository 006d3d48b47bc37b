"""Annotations kept from the user's HybrIK / I2L 3DPW JSON files.

Each augmented frame gets a copy of its source frame's image entry, re-pointed at the
augmented file, and the source frame's annotations are kept as they are: new ids and
this export's occlusion fields are set, every other field is copied *as the user's
file spells it*. Which annotation is the occluded subject comes from ``person_id``
when the JSON has it, else from matching the body pose against the video's ground
truth. The per-joint occlusion labels use the user's joints (:class:`JointLabeler`);
the silhouette coverage is the one of the ground-truth mesh, ``null`` where the
sequence files and SMPL models cannot be read here.

Why the annotations are not parsed: a 3DPW annotation file is hundreds of megabytes
of floats, and turning every float into a Python object (and back) was most of the
first export. msgspec decodes each annotation into its keys and the raw JSON text of
each value (``msgspec.Raw``); only ``image_id``, ``person_id`` and the two joint
arrays the labels need are parsed, and the raw values are written back verbatim. The
file is first compacted when it has whitespace (``json.dump``'s default separators),
so the output is compact JSON either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
import numpy as np
import orjson

from farm.errors import DataError
from farm.export import annotations as ann_mod
from farm.export.sources import RECORDS_VERSION, VideoRecords
from farm.labels.compute import JointLabeler, Reference, reference_labels
from farm.labels.ground_truth import (
    GroundTruthInputs,
    SubjectFrames,
    frame_indices,
    short_digest,
    stat_key,
    subject_frames,
)
from farm.storage.finished_videos import VideoEntry
from farm.util.raw_json import error_place, parse_many

#: The fields of an image HybrIK's loader reads; the export sets them itself.
IMAGE_FIELDS = ("id", "file_name", "sequence", "width", "height", "cam_param")
#: Annotation values, undecoded.
RawAnnotation = dict[str, msgspec.Raw]


class _UserFile(msgspec.Struct):
    images: list[dict[str, Any]]
    annotations: list[RawAnnotation]


_DECODER = msgspec.json.Decoder(_UserFile)


@dataclass
class _SourceImage:
    image: dict
    file: Path
    annotations: list[RawAnnotation] = field(default_factory=list)


class _Found(NamedTuple):
    """One of the user's annotations, on one frame of the video."""

    row: int  # the frame's position in the video
    img_id: int  # the augmented frame's image id
    src: _SourceImage
    ann: RawAnnotation
    focal: list[float]
    princpt: list[float]


def _value(raw: msgspec.Raw | None, file: Path, where: str) -> Any:
    if raw is None:
        raise DataError(file, where, "present (HybrIK's loader reads it)", "missing")
    return orjson.loads(bytes(raw))


def _ann_id(ann: RawAnnotation) -> object:
    """The annotation's id as the user's file has it (for error messages)."""
    raw = ann.get("id")
    try:
        return orjson.loads(bytes(raw)) if raw is not None else None
    except orjson.JSONDecodeError:
        return bytes(raw).decode(errors="replace")


def _camera(img: dict, file: Path, cache: dict) -> tuple[dict, list[float], list[float]]:
    """An image's (rounded cam_param, focal, princpt), parsed once per distinct camera."""
    cam = img["cam_param"]
    try:
        key = (tuple(cam["focal"]), tuple(cam["princpt"]))
        hash(key)
    except (KeyError, TypeError):
        key = None  # malformed: the parse below names it
    if key is None or key not in cache:
        try:
            focal = [float(v) for v in cam["focal"]]
            princpt = [float(v) for v in cam["princpt"]]
            if len(focal) != 2 or len(princpt) != 2:
                raise ValueError
        except (KeyError, TypeError, ValueError):
            raise DataError(
                file, f"images[id={img.get('id')}].cam_param", "focal and princpt, 2 numbers each"
            ) from None
        cache[key] = (ann_mod.cam_param(focal, princpt), focal, princpt)
    return cache[key]


def _joint_block(anns: list[_Found], key: str, counts: tuple[int, ...]) -> np.ndarray:
    """One joints field of a video's annotations as (A, J, 3): parsed in one call when
    every annotation has it with the same shape, else one by one (mixed 24 and 29
    joints, or an error that names the annotation)."""
    raws = [a.ann.get(key) for a in anns]
    block = parse_many(raws) if all(r is not None for r in raws) else None
    if (
        block is not None
        and block.ndim == 3
        and block.shape[1] in counts
        and block.shape[2] == 3
        and np.isfinite(block).all()
    ):
        return block[:, : min(counts[0], 24)]
    return np.stack([_joints(a.ann, key, a.src.file, counts) for a in anns])


def _joints(ann: RawAnnotation, key: str, file: Path, counts: tuple[int, ...]) -> np.ndarray:
    """A joints field of a user's annotation as (J, 3), first 24 of 29 HybrIK joints."""
    where = f"annotations[id={_ann_id(ann)}].{key}"
    value = _value(ann.get(key), file, where)
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(file, where, "numbers") from None
    if a.size not in tuple(3 * j for j in counts) or not np.isfinite(a).all():
        expected = f"{' or '.join(map(str, counts))} x 3 finite numbers"
        raise DataError(file, where, expected, f"{a.shape}")
    return a.reshape(-1, 3)[: min(counts[0], 24)]


def _compact(data: bytes) -> bytes:
    """The file without whitespace between tokens, when a sample of it shows some."""
    head = data[: 1 << 16]
    if b", " in head or b": " in head or b"\n" in head:
        return msgspec.json.format(data, indent=-1)
    return data


def _decode(path: Path) -> _UserFile:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, None, "a HybrIK 3DPW annotation file", "no such file") from None
    try:
        return _DECODER.decode(_compact(data))
    except msgspec.ValidationError as exc:
        expected = "a COCO-style file with images[] and annotations[] of objects"
        raise DataError(path, error_place(exc), expected, str(exc)) from None
    except msgspec.DecodeError as exc:
        raise DataError(path, None, "valid JSON", str(exc)) from None


class HybrikJsonSource:
    """Annotations kept from the user's HybrIK / I2L 3DPW JSON files."""

    def __init__(
        self, files: list[Path], dataset: GroundTruthInputs, *, use_label_files: bool = True
    ):
        self.files = [Path(f) for f in files]
        self.dataset = dataset
        self.use_label_files = use_label_files
        self.description = "kept from " + ", ".join(str(f) for f in self.files)
        self._index: dict[tuple[str, str], _SourceImage] | None = None
        self._key = "|".join(stat_key(f) for f in self.files)

    def prepare(self) -> None:
        """Parse the user's files (once, before the export's workers fork)."""
        self._load()

    def __getstate__(self) -> dict:
        """Sent to an export's spawned workers without the parsed files (each parses
        them again: a spawned process shares no memory)."""
        return {**self.__dict__, "_index": None}

    def _load(self) -> dict[tuple[str, str], _SourceImage]:
        if self._index is not None:
            return self._index
        index: dict[tuple[str, str], _SourceImage] = {}
        for path in self.files:
            doc = _decode(path)
            by_id: dict[int, _SourceImage] = {}
            for i, img in enumerate(doc.images):
                for key in IMAGE_FIELDS:
                    if key not in img:
                        raise DataError(
                            path,
                            f"images[{i}].{key}",
                            "present (HybrIK's loader reads it)",
                            "missing",
                        )
                src = _SourceImage(img, path)
                by_id[int(img["id"])] = src
                index[(str(img["sequence"]), str(img["file_name"]).rsplit("/", 1)[-1])] = src
            for i, ann in enumerate(doc.annotations):
                raw = ann.get("image_id")
                img_id = orjson.loads(bytes(raw)) if raw is not None else None
                if not isinstance(img_id, int) or img_id not in by_id:
                    raise DataError(
                        path,
                        f"annotations[{i}].image_id",
                        "the id of an image in the file",
                        repr(img_id),
                    )
                by_id[img_id].annotations.append(ann)
        self._index = index
        return index

    def digest(self, entry: VideoEntry) -> str:
        try:
            geometry = self.dataset.input_key(entry)
        except DataError:
            geometry = "no-geometry"
        return short_digest("hybrik", str(RECORDS_VERSION), self._key, geometry)

    def _mesh(self, entry: VideoEntry):  # noqa: ANN202 - a cached closure
        """The bodies' vertices for a coverage on another camera (smplx, on first use)."""
        cache: list[tuple[list[SubjectFrames], np.ndarray] | None] = []

        def mesh() -> tuple[list[SubjectFrames], np.ndarray] | None:
            if not cache:
                try:
                    seq = self.dataset.sequence(entry)
                    bodies = subject_frames(self.dataset, entry, seq, frame_indices(seq, entry))
                    cache.append((bodies, self.dataset.model(entry, seq.subjects[0].gender).faces))
                except (DataError, OSError):
                    cache.append(None)
            return cache[0]

        return mesh

    def records(self, entry: VideoEntry, slot: int) -> VideoRecords:
        index = self._load()
        out = VideoRecords(raw_values=True)
        cameras: dict[tuple, tuple[dict, list[float], list[float]]] = {}
        anns: list[_Found] = []
        for row, frame in enumerate(entry.frames):
            src_name = entry.images[row].rsplit("/", 1)[-1]
            src = index.get((entry.sequence, src_name))
            if src is None:
                # The user's JSON has no entry for this frame (HybrIK's files leave out
                # frames without a valid pose): no annotation to carry over.
                continue
            img = src.image
            img_id = ann_mod.image_id(slot, frame)
            cam_param, focal, princpt = _camera(img, src.file, cameras)
            extra = {k: v for k, v in img.items() if k not in IMAGE_FIELDS}
            out.images.append(
                ann_mod.image_record(
                    img_id=img_id, video=entry.video, split=entry.split, sequence=entry.sequence,
                    frame=frame, source_file_name=src_name, width=int(img["width"]),
                    height=int(img["height"]), camera=cam_param, extra=extra,
                )
            )  # fmt: skip
            if not src.annotations:
                out.frames_without_annotation += 1
            anns += [_Found(row, img_id, src, a, focal, princpt) for a in src.annotations]
        if not anns:
            return out
        ref = reference_labels(self.dataset, entry, use_file=self.use_label_files)
        if ref.labels is None:
            out.label_sources["videos without ground truth here"] += 1
        else:
            out.label_sources["videos from labels.npz" if ref.from_file else "videos computed"] += 1
        persons = np.array([self._person(a.ann, a.src.file, ref, a.row) for a in anns])
        sizes = [(int(a.src.image["width"]), int(a.src.image["height"])) for a in anns]
        labeler = JointLabeler(entry, ref, self._mesh(entry))
        labels = labeler.labels(
            np.array([a.row for a in anns]),
            persons,
            _joint_block(anns, "smpl_joint_cam", (24, 29)),
            _joint_block(anns, "h36m_joints", (17,)),
            np.array([a.focal for a in anns], dtype=np.float64),
            np.array([a.princpt for a in anns], dtype=np.float64),
            np.array(sizes, dtype=np.int64),
        )
        out.label_sources["annotations labelled from labels.npz"] += labeler.from_reference
        out.label_sources["annotations labelled from the masks"] += labeler.from_mask
        for a, person, lab in zip(anns, persons.tolist(), labels, strict=True):
            out.annotations.append(
                ann_mod.derived_annotation(
                    a.ann, ann_id=ann_mod.annotation_id(a.img_id, person), img_id=a.img_id,
                    person_id=person, occluded=person == entry.subject, video=entry.video,
                    labels=lab,
                )
            )  # fmt: skip
        return out

    @staticmethod
    def _person(ann: RawAnnotation, file: Path, ref: Reference, row: int) -> int:
        ann_id = _ann_id(ann)
        if "person_id" in ann:
            value = orjson.loads(bytes(ann["person_id"]))
            if not isinstance(value, int):
                raise DataError(file, f"annotations[id={ann_id}].person_id", "an integer")
            return value
        where = f"annotations[id={ann_id}].person_id"
        if ref.labels is None or not ref.labels.subjects:
            raise DataError(
                file, where, "a person_id, or readable sequence files to match the pose against",
                ref.why or "no ground truth for this video",
            )  # fmt: skip
        param = _value(ann.get("smpl_param"), file, f"annotations[id={ann_id}].smpl_param")
        try:
            pose = np.asarray(param["pose"], dtype=np.float64).reshape(72)[3:]
        except (KeyError, TypeError, ValueError):
            raise DataError(
                file, f"annotations[id={ann_id}].smpl_param.pose", "72 numbers"
            ) from None
        subjects = ref.labels.subjects
        dists = [float(np.abs(s.pose_cam[row, 3:] - pose).max()) for s in subjects]
        return subjects[int(np.argmin(dists))].person
