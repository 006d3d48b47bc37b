"""The ledger mark is created exclusively: two ledgers that submit to one new output
root in the same instant cannot both mark it (each read "no mark", then wrote; the
later write replaced the earlier and both went on). Real files, no Redis."""

from __future__ import annotations

from pathlib import Path

import pytest

from farm.errors import SettingsError
from farm.storage.ledger_mark import LEDGER_MARK_REL, claim_output_root, read_ledger_mark
from farm.storage.local_root import LocalRoot


def test_a_local_create_writes_only_where_no_file_is(tmp_path: Path) -> None:
    root = LocalRoot(tmp_path / "out")
    assert root.create_bytes("a/b.json", b"first")
    assert not root.create_bytes("a/b.json", b"second")
    assert root.read_bytes("a/b.json") == b"first"
    assert [p.name for p in (tmp_path / "out" / "a").iterdir()] == ["b.json"]  # no tmp left


class RacedRoot(LocalRoot):
    """A root on which another ledger marks the root right after this one read that
    no mark was there: the interleaving of two simultaneous submits."""

    def __init__(self, path: Path, other_id: str):
        super().__init__(path)
        self.other_id = other_id

    def exists(self, rel: str) -> bool:
        there = super().exists(rel)
        if rel == LEDGER_MARK_REL and not there and self.other_id:
            other, self.other_id = self.other_id, ""
            claim_output_root(LocalRoot(self.path), other, "redis://other:6379/0")
        return there


def test_of_two_ledgers_marking_a_new_root_at_once_one_wins(tmp_path: Path) -> None:
    root = RacedRoot(tmp_path / "out", other_id="ledger-b")
    with pytest.raises(SettingsError, match="another ledger \\(id ledger-b"):
        claim_output_root(root, "ledger-a", "redis://a:6379/0")
    mark = read_ledger_mark(root)
    assert mark is not None and mark.ledger_id == "ledger-b"
    # The same race against this ledger's own mark (a second submit of its own) is fine.
    again = RacedRoot(tmp_path / "out2", other_id="ledger-a")
    assert claim_output_root(again, "ledger-a", "redis://a:6379/0").ledger_id == "ledger-a"
