"""A new attempt's clean-up of an earlier attempt's staging folder cannot eat into a
video that earlier attempt promotes at the same moment (its owner frozen past its
lease, then resumed). Real files, the real promotion (one rename); the interleaving is
forced by running the late owner's promotion inside the clean-up's first unlink."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from farm.storage.layout import MANIFEST
from farm.storage.layout import promote as promote_by_rename
from farm.worker.workspace import remove_stale_staging

FILES = 50


def _staged(folder: Path) -> None:
    folder.mkdir(parents=True)
    for i in range(FILES):
        (folder / f"image_{i:05d}.jpg").write_bytes(b"\xff\xd8 frame")
    (folder / MANIFEST).write_text("{}")


def test_a_promotion_racing_the_clean_up_leaves_no_half_video(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_dir = tmp_path / "staging" / "run"
    old = run_dir / "vid.attempt1.aaaa"
    new = run_dir / "vid.attempt2.bbbb"
    final = tmp_path / "train" / "seq" / "vid"
    _staged(old)
    new.mkdir()
    real_unlink = os.unlink
    raced: list[object] = []

    def unlink(path: object, *args: object, **kw: object) -> None:
        if not raced:  # the late owner's rename, in the middle of the clean-up
            try:
                raced.append(promote_by_rename(old, final))
            except (OSError, ValueError) as exc:  # gone: no staging, no manifest
                raced.append(exc)
        real_unlink(path, *args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "unlink", unlink)
    remove_stale_staging(new, "vid")
    monkeypatch.setattr(os, "unlink", real_unlink)
    assert raced, "the clean-up removed nothing"
    # Either the promotion lost (nothing visible) or it won whole: never half a video.
    if final.exists():
        assert len(list(final.iterdir())) == FILES + 1, sorted(final.iterdir())
    else:
        assert isinstance(raced[0], OSError | ValueError), raced
    assert not old.exists() and new.is_dir()
    assert not [p for p in run_dir.iterdir() if p.name.startswith(".removing.")]


def test_a_promotion_before_the_clean_up_is_left_alone(tmp_path: Path) -> None:
    run_dir = tmp_path / "staging" / "run"
    old, new = run_dir / "vid.attempt1.aaaa", run_dir / "vid.attempt2.bbbb"
    final = tmp_path / "vid"
    _staged(old)
    new.mkdir()
    assert promote_by_rename(old, final)
    remove_stale_staging(new, "vid")
    assert len(list(final.iterdir())) == FILES + 1
