"""files.py: outputs land exactly where asked, complete or not at all."""

import json
import re

import numpy as np
import pytest

from ddcccae_core.common.errors import OutputError
from ddcccae_core.common.files import write_text, atomic_path, check_output_dir, check_output_path, write_npy, writing


def test_write_npy_writes_exactly_the_given_path(tmp_path):
    # np.save(name) would append .npy to a name without it; through a file object it cannot
    data = np.arange(12, dtype=np.float32).reshape(3, 4)
    path = write_npy(tmp_path / "positions.data", data)
    assert path == tmp_path / "positions.data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["positions.data"]
    np.testing.assert_array_equal(np.load(path, allow_pickle=False), data)


def test_write_npy_refuses_object_arrays_and_keeps_the_old_file(tmp_path):
    old = tmp_path / "out.npy"
    old.write_bytes(b"old")
    with pytest.raises(ValueError):
        write_npy(old, np.array([{}], dtype=object))
    assert old.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npy"]


def test_an_interrupted_write_leaves_the_destination_and_no_temporary_file(tmp_path):
    old = tmp_path / "take.bvh"
    old.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(old) as tmp:
            tmp.write_bytes(b"half a fi")
            raise KeyboardInterrupt
    assert old.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.bvh"]


def test_writing_turns_an_os_error_into_one_output_error(tmp_path):
    with pytest.raises(OutputError, match=r"cannot write .*out\.csv: No such file or directory"):
        with writing(tmp_path / "out.csv") as tmp:
            (tmp.parent / "missing" / "x").write_text("x")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("place", ["/proc", "/sys"])
def test_an_unwritable_folder_is_found_before_the_work_even_for_root(place):
    # os.access answers yes for root everywhere; the probe file is the real test
    with pytest.raises(OutputError, match=f"cannot write in {place}"):
        check_output_path(f"{place}/x.npy", what="-o", suffixes=(".npy",))


def test_check_output_dir_refuses_a_file_and_leaves_it(tmp_path):
    f = tmp_path / "study"
    f.write_bytes(b"keep")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        check_output_dir(f)
    assert f.read_bytes() == b"keep"
    new = check_output_dir(tmp_path / "new" / "folder")
    assert new == tmp_path / "new" / "folder" and not (tmp_path / "new").exists()  # made by the first write
    assert [p.name for p in tmp_path.iterdir()] == ["study"]  # the probe is gone
    write_text(new / "a.txt", "x")
    assert (new / "a.txt").read_text() == "x"


# ----------------------------------------------------------------------------- JSON bounds


@pytest.mark.parametrize("text, words", [
    ("[" * 65 + "]" * 65, "nested 65 deep, more than the 64"),
    ("[" * 200_000, "nested 200000 deep"),
    ("1" + "0" * 4400, r"integer 100000000000…\(4401 digits\) is out of range"),
    (str(2 ** 53 + 1), "out of range"),
    ("-1e400", "number -1e400 is out of range"),
    ('{"a": NaN}', "NaN is not a JSON number"),
    ("[Infinity]", "Infinity is not a JSON number"),
    ('{"a": 1', "not valid JSON \\(line 1 column 8"),
])
def test_json_past_its_bounds_is_one_error_naming_the_file(tmp_path, text, words):
    from ddcccae_core.common.errors import StudyError
    from ddcccae_core.common.files import read_json

    path = tmp_path / "x.json"
    path.write_text(text)
    with pytest.raises(StudyError, match=f"^{re.escape(str(path))}: .*{words}"):
        read_json(path, "test file", StudyError)


def test_json_within_its_bounds_reads_as_json_does(monkeypatch):
    from ddcccae_core.common import limits
    from ddcccae_core.common.errors import StudyError
    from ddcccae_core.common.files import parse_json

    deep = "[" * 63 + "]" * 63  # 64 deep inside the object
    data = {"s": "[[[[" * 100 + '\\"{', "big": 2 ** 53, "neg": -(2 ** 53), "f": 1.5e308, "tiny": 5e-324,
            "deep": json.loads(deep)}
    assert parse_json(json.dumps(data), "x", StudyError) == data
    monkeypatch.setattr(limits, "JSON_MAX_BYTES", 2 ** 20)
    with pytest.raises(StudyError, match="x: 1048577 characters of JSON is more than the 1 MiB"):
        parse_json(" " * (2 ** 20 + 1), "x", StudyError)
