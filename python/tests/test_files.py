"""Whole-or-nothing writes: the permissions of a plain open, no temporary file left, the old file
kept when the writer fails."""

from __future__ import annotations

import os

import pytest

from derain.files import atomic_write, atomic_write_bytes, atomic_write_text


def test_a_written_file_has_the_permissions_a_plain_open_gives(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "report.md", "# table\n")
        (tmp_path / "plain.md").write_text("# table\n")
    finally:
        os.umask(old)
    assert path.read_text() == "# table\n"
    # mkstemp alone makes 0600: a shared recording or run would be private to its writer
    assert oct(path.stat().st_mode & 0o777) == oct((tmp_path / "plain.md").stat().st_mode & 0o777) == "0o644"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.md", "report.md"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary_one(tmp_path):
    path = atomic_write_bytes(tmp_path / "frame.png", b"old")

    def fails(tmp: str) -> None:
        assert tmp.endswith(".tmp.png")  # the target's suffix, for writers that choose a format by it
        with open(tmp, "wb") as f:
            f.write(b"half a fr")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, fails)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]


def test_an_output_folder_that_is_or_lies_under_a_file_is_refused_naming_the_option(tmp_path):
    from derain.files import check_out_folder

    a_file = tmp_path / "a-file"
    a_file.write_text("mine")
    check_out_folder(tmp_path / "new" / "deeper")  # folders still to be made are fine
    check_out_folder(tmp_path)
    with pytest.raises(ValueError, match=r"--runs .*a-file: is a file, not a run folder$"):
        check_out_folder(a_file, "--runs", "run folder")
    with pytest.raises(ValueError, match=r"--out .*deeper: lies under the file .*a-file, not a folder$"):
        check_out_folder(a_file / "sub" / "deeper")
    assert a_file.read_text() == "mine"
