"""ddcccae_core.files: outputs land whole or not at all, and bad destinations fail up front."""

import os

import pytest

from ddcccae_core import files
from ddcccae_core.errors import OutputError


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "motion.npy"
    out.write_bytes(b"old")
    for exc in (RuntimeError("disk full"), KeyboardInterrupt()):
        with pytest.raises(type(exc)):
            with files.atomic_path(out) as tmp:
                tmp.write_bytes(b"half a fi")
                raise exc
        assert out.read_bytes() == b"old"
        assert sorted(os.listdir(tmp_path)) == ["motion.npy"]


def test_a_finished_write_replaces_the_file_and_keeps_the_suffix(tmp_path):
    out = tmp_path / "motion.bvh"
    out.write_text("old")
    with files.atomic_path(out) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".bvh" and not tmp.exists()
        tmp.write_text("new")
    assert out.read_text() == "new"
    assert sorted(os.listdir(tmp_path)) == ["motion.bvh"]


def test_nothing_written_is_an_error_and_the_old_file_stays(tmp_path):
    out = tmp_path / "a.txt"
    out.write_text("old")
    with pytest.raises(OutputError, match="nothing was written"):
        with files.atomic_path(out):
            pass
    assert out.read_text() == "old"


@pytest.mark.parametrize("case, message", [
    ("folder", "is a directory"),
    ("missing_parent", "does not exist"),
    ("input", "is also an input"),
    ("suffix", "must end in .npy"),
    ("empty", "no path given"),
])
def test_bad_destinations_are_refused_before_any_work(tmp_path, case, message):
    speech = tmp_path / "speech.wav"
    speech.write_bytes(b"RIFF")
    path = {"folder": tmp_path, "missing_parent": tmp_path / "no" / "x.npy", "input": speech,
            "suffix": tmp_path / "out.txt", "empty": ""}[case]
    with pytest.raises(OutputError, match=message):
        files.check_output_path(path, what="-o", suffixes=(".npy",) if case == "suffix" else None,
                                inputs=[speech])
    assert speech.read_bytes() == b"RIFF"


def test_output_folder_checks(tmp_path):
    a_file = tmp_path / "f"
    a_file.write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        files.check_output_dir(a_file)
    made = files.check_output_dir(tmp_path / "new" / "study")
    assert made.is_dir()


def test_write_text_reports_an_unwritable_place_in_one_line(tmp_path):
    with pytest.raises(OutputError, match="cannot write"):
        files.write_text(tmp_path / "missing" / "x.txt", "hello")
