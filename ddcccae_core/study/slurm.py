"""A study's stimuli as a SLURM array job (``addon/batch.py stimuli PLAN --out DIR --slurm N``).

The array's task ``I`` of ``N`` runs ``batch.py stimuli PLAN --out DIR --shard I/N``: the
sharding, resume (videos that pass :func:`stimuli.video_complete` are skipped), per-job
claims and logs of an ordinary run, nothing else. This module checks the ``sbatch``
options before anything is written, writes the job script and tells which videos of a
study are still missing (docs/stimuli.md, "On a cluster"). Standard library only (it runs
inside Blender too); it never calls the scheduler itself.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

from ..common.errors import RangeError
from ..common.limits import MAX_CPUS_PER_TASK, MAX_SLURM_TASKS, SLURM_MEM_MAX_MB, SLURM_MEM_MIN_MB, SLURM_TIME_MAX_S, SLURM_TIME_MIN_S, check_number


SCRIPT = "render.sbatch"
#: The array's ``--array=1-N`` line, read back by :func:`tasks_of_script`.
_ARRAY_LINE = re.compile(r"^#SBATCH --array=1-(\d+)\s*$", re.MULTILINE)
#: A partition name as sbatch takes it: letters, digits, ``_ . -``; several joined by commas.
_PARTITION = re.compile(r"^[A-Za-z0-9_.-]{1,64}(,[A-Za-z0-9_.-]{1,64})*$")
_TIME = re.compile(r"^(?:(\d{1,3})-)?(\d{1,4}):(\d{2}):(\d{2})$")
_MEM = re.compile(r"^(\d{1,12})([KMGT]?)$", re.IGNORECASE)
_MEM_MB = {"K": 1 / 1024, "": 1, "M": 1, "G": 1024, "T": 1024 * 1024}
#: Characters a path on an ``#SBATCH`` line cannot hold: sbatch splits its lines at white
#: space, does not undo shell quoting there, and expands ``%`` in --output (``%A``, ``%a``).
_SCRIPT_PATH_BAD = re.compile(r"[\s%\"'\\]|[^\x20-\x7e]")


def _duration(seconds: int) -> str:
    days, rest = divmod(int(seconds), 86400)
    text = f"{rest // 3600:02d}:{rest % 3600 // 60:02d}:{rest % 60:02d}"
    return f"{days}-{text}" if days else text


def check_tasks(n, n_jobs: int) -> int:
    """The array's task count: an integer from 1 to :data:`MAX_SLURM_TASKS` and at most
    ``n_jobs`` (a task without a job would render nothing). RangeError with one line."""
    n = check_number(n, "--slurm", 1, MAX_SLURM_TASKS, integer=True)
    if n > n_jobs:
        raise RangeError(f"--slurm {n}: the study has only {n_jobs} jobs; use at most {n_jobs} tasks")
    return n


def parse_time(text: str) -> str:
    """``--time``: ``MINUTES``, ``HH:MM:SS`` or ``D-HH:MM:SS`` from 1 minute to 365 days ->
    the same time as sbatch's ``[D-]HH:MM:SS``. RangeError with one line (an argparse
    ``type=``)."""
    lo, hi = _duration(SLURM_TIME_MIN_S), _duration(SLURM_TIME_MAX_S)
    bad = RangeError(f"--time must be MINUTES, HH:MM:SS or D-HH:MM:SS from {lo} to {hi}, got {text!r}")
    text = str(text).strip()
    if text.isdigit() and len(text) <= 9:
        seconds = int(text) * 60
    else:
        m = _TIME.match(text)
        if m is None:
            raise bad
        days, hours, minutes, secs = (int(v) if v else 0 for v in m.groups())
        if minutes >= 60 or secs >= 60 or (days and hours >= 24):
            raise bad
        seconds = ((days * 24 + hours) * 60 + minutes) * 60 + secs
    if not SLURM_TIME_MIN_S <= seconds <= SLURM_TIME_MAX_S:
        raise bad
    return _duration(seconds)


def parse_mem(text: str) -> str:
    """``--mem``: memory per task, an integer with an optional unit K, M (the default), G
    or T as sbatch takes it, from 1 MB to 16 TB -> sbatch's form in whole megabytes
    (``4G`` -> ``4096M``). RangeError with one line (an argparse ``type=``)."""
    m = _MEM.match(str(text).strip())
    mb = int(m.group(1)) * _MEM_MB[m.group(2).upper()] if m else None
    if mb is None or not SLURM_MEM_MIN_MB <= mb <= SLURM_MEM_MAX_MB:
        raise RangeError(f"--mem must be an integer of megabytes with an optional unit K, M, G or T "
                         f"(e.g. 4G), from {SLURM_MEM_MIN_MB}M to {SLURM_MEM_MAX_MB // (1024 * 1024)}T, "
                         f"got {text!r}")
    return f"{int(-(-mb // 1))}M"


def parse_cpus(text: str) -> int:
    """``--cpus-per-task``: an integer from 1 to :data:`MAX_CPUS_PER_TASK` (an argparse ``type=``)."""
    try:
        value = int(text)
    except ValueError:
        value = text
    return check_number(value, "--cpus-per-task", 1, MAX_CPUS_PER_TASK, integer=True)


def parse_partition(text: str) -> str:
    """``--partition``: one partition name or several joined by commas, each of letters,
    digits and ``_ . -`` (what sbatch accepts as a name), at most 64 characters."""
    if not _PARTITION.match(str(text)):
        raise RangeError(f"--partition must be a partition name of letters, digits, '_', '.' or '-' "
                         f"(several joined by commas), got {text!r}")
    return str(text)


def check_script_path(path: Path, what: str) -> Path:
    """A path that goes onto an ``#SBATCH`` line (the tasks' log folder): RangeError when it
    holds white space, quotes, a backslash, ``%`` or a non-ASCII character."""
    if _SCRIPT_PATH_BAD.search(str(path)):
        raise RangeError(f"{what} {path}: a SLURM job script cannot name a folder with spaces, quotes, "
                         "'\\', '%' or non-ASCII characters; choose another --out")
    return path


def script(command: list[str], *, out: Path, tasks: int, name: str, cpus: int, partition: str | None = None,
           time: str | None = None, mem: str | None = None) -> str:
    """The array job's script: ``tasks`` tasks, task I running ``command`` followed by
    ``--shard I/tasks``, each logging to ``out/slurm/render-<job>_<I>.log`` (appended:
    a re-submitted task keeps the earlier run's lines). ``cpus`` CPUs per task, which the
    renderer uses as its threads (``SLURM_CPUS_PER_TASK``); ``time`` ([D-]HH:MM:SS),
    ``mem`` (megabytes, ``4096M``) and ``partition`` only when given."""
    logs = check_script_path(Path(out) / "slurm", "--out")
    lines = ["#!/bin/bash",
             f"# Written by addon/batch.py stimuli --slurm {tasks} (docs/stimuli.md, \"On a cluster\").",
             f"# Submit: sbatch {shlex.quote(str(logs / SCRIPT))}",
             "# Only some tasks again (e.g. those --status names): sbatch --array=2,5 <this file>",
             f"#SBATCH --job-name={re.sub(r'[^A-Za-z0-9_.-]', '_', name)[:64] or 'stimuli'}",
             f"#SBATCH --array=1-{tasks}",
             "#SBATCH --ntasks=1",
             f"#SBATCH --cpus-per-task={cpus}",
             f"#SBATCH --output={logs}/render-%A_%a.log",
             "#SBATCH --open-mode=append"]
    lines += [f"#SBATCH --partition={partition}"] * (partition is not None)
    lines += [f"#SBATCH --time={time}"] * (time is not None)
    lines += [f"#SBATCH --mem={mem}"] * (mem is not None)
    lines += ["set -u",
              'echo "slurm: task ${SLURM_ARRAY_TASK_ID}/' + str(tasks) + ' of array job ${SLURM_ARRAY_JOB_ID}'
              ' on $(hostname), started $(date -u +%Y-%m-%dT%H:%M:%S.%3NZ)"',
              "exec " + " ".join(shlex.quote(str(c)) for c in command)
              + f' --shard "${{SLURM_ARRAY_TASK_ID}}/{tasks}"', ""]
    return "\n".join(lines)


def tasks_of_script(out: Path) -> int | None:
    """N of the array job script in ``out/slurm/``, or None when there is none."""
    try:
        m = _ARRAY_LINE.search((Path(out) / "slurm" / SCRIPT).read_text(encoding="utf-8"))
    except OSError:
        return None
    return int(m.group(1)) if m else None


def shard_of(index: int, n: int) -> int:
    """The shard (1-based, of ``n``) that renders job number ``index`` (0-based) of the
    study: the inverse of :func:`stimuli.shard`."""
    return index % n + 1
