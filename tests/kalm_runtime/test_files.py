"""atomic_write: the new file appears whole or not at all, the previous version is kept as .bak, a failed write
changes nothing and leaves no temporary file; refuse_existing names the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kalm_runtime.files import ExistingFileError, atomic_write, atomic_write_text, backup_path, refuse_existing


def test_a_first_write_makes_the_file_and_no_backup(tmp_path: Path) -> None:
    target = tmp_path / "new" / "skill.json"
    assert atomic_write_text(target, "{}") == target
    assert target.read_text() == "{}"
    assert not backup_path(target).exists()
    assert sorted(p.name for p in target.parent.iterdir()) == ["skill.json"]


def test_a_second_write_keeps_the_previous_version_as_bak(tmp_path: Path) -> None:
    target = tmp_path / "keypoints.json"
    atomic_write_text(target, "one")
    atomic_write_text(target, "two")
    assert target.read_text() == "two" and backup_path(target).read_text() == "one"
    assert backup_path(target).name == "keypoints.json.bak"
    atomic_write_text(target, "three")
    assert backup_path(target).read_text() == "two"  # one generation
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keypoints.json", "keypoints.json.bak"]


def test_a_write_that_raises_leaves_the_old_file_and_its_backup_intact(tmp_path: Path) -> None:
    target = tmp_path / "checkpoint.pt"
    atomic_write_text(target, "old")
    atomic_write_text(target, "current")

    def half_then_fail(temporary: Path) -> None:
        temporary.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, half_then_fail)
    assert target.read_text() == "current" and backup_path(target).read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "checkpoint.pt.bak"]


def test_the_temporary_file_keeps_the_suffix_writers_choose_their_format_by(tmp_path: Path) -> None:
    target = tmp_path / "keypoints.npz"
    seen = []

    def save(temporary: Path) -> None:
        seen.append(temporary)
        np.savez_compressed(temporary, positions=np.ones((2, 3)))  # would append .npz to any other suffix

    atomic_write(target, save)
    assert seen[0].parent == tmp_path and seen[0].suffix == ".npz" and seen[0] != target
    with np.load(target) as data:
        np.testing.assert_array_equal(data["positions"], np.ones((2, 3)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keypoints.npz"]


def test_no_backup_when_asked(tmp_path: Path) -> None:
    target = tmp_path / "round1_grid.png"
    atomic_write_text(target, "a", backup=False)
    atomic_write_text(target, "b", backup=False)
    assert target.read_text() == "b" and not backup_path(target).exists()


def test_refuse_existing_names_the_file_only_when_it_exists_and_is_not_allowed(tmp_path: Path) -> None:
    target = tmp_path / "checkpoint.pt"
    refuse_existing(target, allowed=False)  # nothing there yet
    target.write_text("trained")
    refuse_existing(target, allowed=True)
    with pytest.raises(ExistingFileError, match=rf"^{target} already exists$") as caught:
        refuse_existing(target, allowed=False)
    assert caught.value.path == target
