"""ddcccae_core.study.slurm (the array job script and its option checks) and files.Claim (the
per-job claims two runs of one shard share); the real cluster is the slurm tier's."""

import subprocess
import sys
from pathlib import Path

import pytest

from ddcccae_core.common import files
from ddcccae_core.study import slurm
from ddcccae_core import study as stimuli
from ddcccae_core.common.errors import RangeError


@pytest.mark.parametrize("text, expected", [
    ("10", "00:10:00"), ("1:00:00", "01:00:00"), ("00:01:00", "00:01:00"), ("36:00:00", "1-12:00:00"),
    ("2-12:30:00", "2-12:30:00"), ("365-00:00:00", "365-00:00:00"),
])
def test_time_takes_sbatch_forms(text, expected):
    assert slurm.parse_time(text) == expected


@pytest.mark.parametrize("text", ["0", "00:00:59", "1:60:00", "1:00:60", "1-24:00:00", "366-00:00:00",
                                  "-1", "1.5", "soon", "", "1:2:3"])
def test_time_refuses_the_rest(text):
    with pytest.raises(RangeError, match="--time"):
        slurm.parse_time(text)


@pytest.mark.parametrize("text, expected", [("512", "512M"), ("4G", "4096M"), ("4g", "4096M"),
                                            ("2048K", "2M"), ("1536K", "2M"), ("16T", f"{16 * 1024 * 1024}M")])
def test_mem_is_whole_megabytes(text, expected):
    assert slurm.parse_mem(text) == expected


@pytest.mark.parametrize("text", ["0", "1K", "17T", "4X", "-1G", "1.5G", "", "G"])
def test_mem_refuses_the_rest(text):
    with pytest.raises(RangeError, match="--mem"):
        slurm.parse_mem(text)


@pytest.mark.parametrize("text", ["ci", "gpu,short", "a.b-c_d"])
def test_partition_names(text):
    assert slurm.parse_partition(text) == text


@pytest.mark.parametrize("text", ["", "a b", "a;b", "a,", "$(id)", "x" * 65])
def test_partition_refused(text):
    with pytest.raises(RangeError, match="--partition"):
        slurm.parse_partition(text)


def test_tasks_at_most_the_jobs():
    assert slurm.check_tasks(3, 8) == 3
    for n in (0, 9, 1001, True, "3"):
        with pytest.raises(RangeError, match="--slurm"):
            slurm.check_tasks(n, 8)


def test_script_runs_shard_i_of_n_and_quotes_the_command(tmp_path):
    text = slurm.script(["/opt/py thon", "batch.py", "stimuli", "plan's.toml", "--out", str(tmp_path)],
                        out=tmp_path, tasks=4, name="stimuli-x y", cpus=2, time="01:00:00", mem="4096M")
    assert "#SBATCH --array=1-4\n" in text and "#SBATCH --cpus-per-task=2\n" in text
    assert f"#SBATCH --output={tmp_path}/slurm/render-%A_%a.log\n" in text
    assert "#SBATCH --time=01:00:00\n#SBATCH --mem=4096M\n" in text and "--partition" not in text
    assert "#SBATCH --job-name=stimuli-x_y\n" in text
    assert "exec '/opt/py thon' batch.py stimuli 'plan'\"'\"'s.toml'" in text
    assert text.rstrip().endswith('--shard "${SLURM_ARRAY_TASK_ID}/4"')
    (tmp_path / "slurm").mkdir()
    (tmp_path / "slurm" / slurm.SCRIPT).write_text(text)
    assert slurm.tasks_of_script(tmp_path) == 4
    done = subprocess.run(["bash", "-n", str(tmp_path / "slurm" / slurm.SCRIPT)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize("bad", ["my study", "study%A", "st'udy", "stüdy"])
def test_script_refuses_a_folder_sbatch_cannot_name(tmp_path, bad):
    with pytest.raises(RangeError, match="--out"):
        slurm.script(["python"], out=tmp_path / bad, tasks=1, name="x", cpus=1)


def test_shard_of_inverts_shard():
    jobs = [{"id": str(k)} for k in range(11)]
    for n in (1, 3, 11):
        for i in range(1, n + 1):
            assert all(slurm.shard_of(int(j["id"]), n) == i for j in stimuli.shard(jobs, i, n))


def test_a_claim_is_exclusive_and_held_by_a_child_until_it_ends(tmp_path):
    path = tmp_path / ".partial" / "job.lock"
    first = files.Claim.take(path)
    assert first is not None and path.exists()
    assert files.Claim.take(path) is None  # another open file: refused while held
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE,
                             pass_fds=(first.fd,))
    try:
        import os

        os.close(first.fd)  # the parent lets go (as a killed one would): the child still holds it
        first.fd = None
        assert files.Claim.take(path) is None
    finally:
        child.communicate(b"", timeout=30)
    second = files.Claim.take(path)  # the child has ended: free again
    assert second is not None
    second.release()
    assert not path.exists()
    third = files.Claim.take(path)
    assert third is not None and Path(third.path) == path
    third.release()
