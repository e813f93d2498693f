# SPDX-License-Identifier: GPL-3.0-or-later
"""``batch.py stimuli``: render every stimulus of a study plan (or of one shard) with
``--jobs`` renderer processes (``batch.py render-job``, one job each), retrying a renderer
that dies; or write (``--slurm N``) and submit a SLURM array of shards, or report the
videos still missing (``--status``). docs/stimuli.md."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ...ddcccae_core import study
from ...ddcccae_core.common import errors, files
from ...ddcccae_core.study import slurm
from .import_check import ImportCheck
from .options import check_stimuli
from .process import RUN, SCRIPT, Progress, batch_command, import_bpy, say, signal_name

#: A stimulus job whose renderer process dies (a signal, or an exit without an ``error:``
#: line) is started again at most this many times.
RETRIES = 2


class StimuliFailed(Exception):
    """Some stimuli did not render although the study was fine (exit 1)."""


def _worker_command(out: Path, job_file: Path) -> list[str]:
    """How to start one more renderer like this one: Blender itself, or this Python with bpy."""
    return batch_command(["render-job", "--out", str(out), "--job", str(job_file)])


def _task_command(args, plan: Path, out: Path) -> list[str]:
    """What each task of a SLURM array runs, before its ``--shard I/N``: ``--blender``, or
    the Blender executable running this command, or this same Python (the bpy wheel)."""
    script = str(SCRIPT)
    tail = ["stimuli", str(plan), "--out", str(out), "--jobs", str(args.jobs)]
    bpy = sys.modules.get("bpy")
    blender = args.blender or (getattr(bpy.app, "binary_path", "") if bpy is not None else "")
    if blender:
        return [str(Path(blender).absolute()), "-b", "--factory-startup", "-P", script, "--", *tail]
    return [sys.executable, script, *tail]


def _stimuli_slurm(args, plan: Path, out: Path) -> int:
    """``--slurm N``: check every option and path, then write the study files and
    ``out/slurm/render.sbatch``; with ``--submit`` submit it (``sbatch --parsable``) and print
    the job id, else print the command that submits it. Renders nothing."""
    import subprocess

    if args.blender is not None:
        blender = Path(args.blender)
        if not blender.is_file() or not os.access(blender, os.X_OK):
            raise errors.GestureError(f"--blender {blender}: " + ("not an executable file" if blender.exists()
                                                                   else "not found"))
    sbatch = shutil.which("sbatch") if args.submit else None
    if args.submit and sbatch is None:
        raise errors.GestureError("--submit: sbatch is not on the PATH (run this where SLURM's commands are, "
                                  "or leave out --submit and submit DIR/slurm/render.sbatch there)")
    slurm.check_script_path(out, "--out")
    study_plan = study.load_plan(plan)
    n_jobs = len(study.expand(study_plan).jobs)
    tasks = slurm.check_tasks(args.slurm, n_jobs)
    files.check_output_dir(out)
    path = out / "slurm" / slurm.SCRIPT
    files.check_output_path(path, what="--out", create_parent=True)
    text = slurm.script(_task_command(args, plan, out), out=out, tasks=tasks,
                        name=f"stimuli-{study_plan.name}", cpus=args.cpus_per_task or 1,
                        partition=args.partition, time=args.time, mem=args.mem)
    study.write_study(plan, out)
    files.write_text(path, text)
    path.chmod(0o755)
    say(f"stimuli: wrote {path}: {tasks} tasks of about {n_jobs / tasks:.1f} videos each, "
        f"{args.cpus_per_task or 1} CPU(s) a task; the tasks log to {path.parent}")
    if not args.submit:
        say(f"submit it with: sbatch {path}")
        return 0
    done = subprocess.run([sbatch, "--parsable", str(path)], capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        lines = (done.stderr.strip() or done.stdout.strip() or f"exit {done.returncode}").splitlines()
        raise StimuliFailed(f"sbatch refused {path}: {lines[-1]}")
    job_id = done.stdout.strip().split(";")[0]
    say(f"submitted array job {job_id} ({tasks} tasks); watch it with: squeue -j {job_id}; "
        f"when it ends: batch.py stimuli {plan} --out {out} --status")
    print(job_id, flush=True)
    return 0


def _stimuli_status(plan: Path, out: Path, tasks: int | None) -> int:
    """``--status``: every video of the study checked as the renderer checks it
    (:func:`stimuli.video_complete`); the missing ones listed with the shard of ``tasks``
    (``--slurm N``, else the N of ``out/slurm/render.sbatch``) that renders them. Writes
    nothing; 0 when all are complete, 1 otherwise."""
    if not (out / "jobs.json").is_file():
        raise errors.GestureError(f"--out {out}: no study there yet (no jobs.json)")
    jobs = study.expand(study.load_plan(plan)).jobs
    tasks = tasks or slurm.tasks_of_script(out)
    missing = [(k, job) for k, job in enumerate(jobs) if not study.video_complete(job, out)]
    say(f"stimuli: {out}: {len(jobs) - len(missing)}/{len(jobs)} videos complete and verified"
        + (f", {len(missing)} missing" if missing else ""))
    for k, job in missing:
        where = f", shard {slurm.shard_of(k, tasks)}/{tasks}" if tasks else ""
        say(f"missing: {job['id']} ({job['output']}{where})")
    if missing and tasks:
        shards = sorted({slurm.shard_of(k, tasks) for k, _ in missing})
        say(f"render them: sbatch --array={','.join(map(str, shards))} {out / 'slurm' / slurm.SCRIPT} "
            "(or submit the whole array again: complete videos are skipped)")
    return 1 if missing else 0


def _stderr_tail(stderr: str, n: int = 30) -> list[str]:
    """The part of a dead renderer's stderr that says where it died: from the C library's
    message (``free(): ...``) or faulthandler's ``Fatal Python error`` on, else its last lines."""
    lines = [ln for ln in stderr.strip().splitlines()
             if not ln.startswith(("EGL Error", "Extension modules:"))]  # noise of every run
    start = next((i for i, ln in enumerate(lines) if ln.startswith("Fatal Python error")), None)
    if start is not None and start > 0 and not lines[start - 1].startswith(("Fatal", "  File")):
        start -= 1  # the line before it is the C library's own message
    return lines[start:start + n] if start is not None else lines[-n:]


@dataclass
class _Attempt:
    proc: object
    job: dict
    number: int  # 1 = first try
    started: float
    tmpdir: Path
    partial: tuple[Path, ...]
    claim: object  # files.Claim, held while the renderer runs


def cmd_stimuli(args) -> int:
    """:func:`_stimuli`, and the study's ``.partial`` folder removed when it is left empty
    (a failed or refused run leaves no empty folder; a folder with another renderer's files
    in it, a shard running beside this one, stays)."""
    try:
        return _stimuli(args)
    finally:
        with contextlib.suppress(OSError):
            (Path(args.out).absolute() / ".partial").rmdir()


def _stimuli(args) -> int:
    """Render every job of a study plan (or of one shard), ``--jobs`` at a time
    (:class:`_Renders`); or ``--status``, or ``--slurm N``."""
    plan, out, i, n = check_stimuli(args)
    if args.status:
        return _stimuli_status(plan, out, args.slurm)
    if args.slurm is not None:
        return _stimuli_slurm(args, plan, out)
    jobs = _planned_jobs(plan, out, i, n)
    # No bpy here: only the renderers need Blender (its import would delay the first one).
    pending = [j for j in jobs if not study.video_complete(j, out)]
    total = len(jobs)
    quality = jobs[0]["render"]["quality"] if jobs else "-"
    env = _renderer_env(args.jobs)
    say(f"stimuli: shard {i}/{n}: {total} jobs, {total - len(pending)} already complete, "
        f"{len(pending)} to render with {args.jobs} process(es) of {env['LP_NUM_THREADS']} thread(s) "
        f"at quality {quality}")
    log = out / ("blender.log" if n == 1 else f"blender-shard{i}of{n}.log")
    with open(log, "a", encoding="utf-8") as f:  # appended: a resumed study keeps the earlier runs' messages
        f.write(f"===== batch.py stimuli {plan} (shard {i}/{n}), {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    renders = _Renders(out, total, pending, parallel=args.jobs, env=env, log=log,
                       progress=Progress(f"stimuli, shard {i}/{n}", "videos rendered"))
    renders.run()
    if renders.progress.tty:
        say()
    failed = renders.failed
    say(f"stimuli: {total - len(failed)}/{total} complete in {time.monotonic() - renders.t0:.1f} s "
        f"-> {out / 'videos'}")
    say(f"Blender's messages: {log}")
    if failed:
        for line in failed:
            say(f"failed: {line}", err=True)
        raise StimuliFailed(f"{len(failed)} of {total} stimuli failed")
    return 0


def _planned_jobs(plan: Path, out: Path, i: int, n: int) -> list[dict]:
    """The study's files written (as ``plan`` does) and the jobs of shard ``i`` of ``n``.
    The character is read once in the bounded import check first, as generate's --rig: a
    file that passes its structure checks but is still hostile fails here in one line,
    before any file is written, instead of in every renderer."""
    character = Path(study.load_plan(plan).render["character"])
    with ImportCheck([(f"{plan}: [render] character {character}", character)], quiet=True) as check:
        planned = study.write_study(plan, out, before_writing=check.finish)  # planned while it reads
    return study.shard(planned.jobs, i, n)


def _renderer_env(parallel: int) -> dict[str, str]:
    """The renderers' environment. Share the cores between the renderers instead of
    oversubscribing them: Mesa's software OpenGL (llvmpipe, what Workbench uses without a
    GPU) starts a thread per core in every process. The cores are the CPUs SLURM gave this
    task (SLURM_CPUS_PER_TASK), else the machine's. A rate set by the user wins."""
    env = dict(os.environ)
    slurm_cpus = os.environ.get("SLURM_CPUS_PER_TASK", "")
    cores = int(slurm_cpus) if slurm_cpus.isdigit() and int(slurm_cpus) > 0 else (os.cpu_count() or 1)
    env.setdefault("LP_NUM_THREADS", str(max(1, cores // parallel)))
    env["PYTHONFAULTHANDLER"] = "1"  # a renderer that crashes names the Python line it was on
    return env


class _Renders:
    """The renderer processes of one ``stimuli`` run: at most ``parallel`` at once, each
    rendering one pending job (``batch.py render-job``), one progress line for them all.

    A job whose renderer process dies (a signal, or an exit without an ``error:`` line) is
    started again, at most :data:`RETRIES` times, each death logged with its signal and the
    end of its stderr; a renderer that died after its video was complete and verified counts
    as done. A job is claimed (``DIR/.partial/<id>.lock``) before its renderer starts, so two
    runs of one shard never render one video at once. An interrupt kills the renderers and
    removes their partial files (:data:`process.RUN`); the next run resumes with the jobs
    whose videos are not complete."""

    def __init__(self, out: Path, total: int, pending: list[dict], *, parallel: int, env: dict,
                 log: Path, progress: Progress):
        self.out, self.total, self.parallel, self.env, self.log = out, total, parallel, env, log
        self.progress = progress
        self.pending = len(pending)
        self.already = self.finished = total - len(pending)
        self.queue = [(job, 1) for job in pending]  # (job, attempt number)
        self.running: list[_Attempt] = []
        # Jobs another process holds the claim of (a second run of the same shard, as SLURM's
        # --requeue can start): tried again every second, after this run's own jobs.
        self.busy: list[tuple[dict, int]] = []
        self.retry_at = 0.0
        self.told: set[str] = set()
        self.failed: list[str] = []
        self.durations: list[float] = []
        self.first_started = False
        self.t0 = time.monotonic()

    def complete(self, job, path=None) -> bool:
        return study.video_complete(job, self.out, path)

    def run(self) -> None:
        """Until every job is done or failed."""
        self.t0 = time.monotonic()
        while self.queue or self.running or self.busy:
            if not self.queue and self.busy and time.monotonic() >= self.retry_at:
                self.queue, self.busy = self.busy, []
            self._start_queued()
            time.sleep(0.05)  # a renderer's end is seen within 50 ms (a few polls cost nothing)
            for attempt in list(self.running):
                if attempt.proc.poll() is not None:
                    self.running.remove(attempt)
                    self._ended(attempt)

    def _start_queued(self) -> None:
        """Start queued jobs while fewer than ``parallel`` renderers run."""
        while self.queue and len(self.running) < self.parallel:
            job, number = self.queue.pop(0)
            # Claimed before it starts, so that two runs of one shard never render one video
            # at once (both would write DIR/.partial/<id>.mp4).
            with RUN.lock:  # an interrupt removes the claim's file with the run's other files
                claim = files.Claim.take(self.out / ".partial" / f"{job['id']}.lock")
                if claim is not None:
                    RUN.add_file(claim.path)
            if claim is None:
                if job["id"] not in self.told:
                    self.told.add(job["id"])
                    self.progress.note(f"{job['id']}: another process is rendering it; waiting for that one")
                self.busy.append((job, number))
                self.retry_at = time.monotonic() + 1.0
                continue
            if self.complete(job):  # the other process finished it meanwhile
                with RUN.lock:
                    claim.release()
                    RUN.files.discard(claim.path)
                self.finished += 1
                say(("\n" if self.progress.tty else "")
                    + f"[{self.finished}/{self.total}] {job['id']} done by another process")
                continue
            self._start(job, number, claim)

    def _start(self, job, number, claim) -> None:
        import json
        import subprocess
        import tempfile

        out = self.out
        with RUN.lock:  # nothing is made between an interrupt's clean-up and the exit
            # Its own temporary folder: Blender's session folder (and a crash log) land there
            # and go with it even when the renderer is killed.
            tmpdir = RUN.add_dir(tempfile.mkdtemp(prefix=f"ddcccae-render-{job['id']}-"))
            partial = tuple(RUN.add_file(out / ".partial" / f"{job['id']}{ext}") for ext in (".mp4", ".wav"))
            # The job as a file, not on a pipe: a renderer that dies before reading it (killed,
            # out of memory) is then a failed attempt, not a broken pipe in this process.
            job_file = tmpdir / "job.json"
            job_file.write_text(json.dumps(job), encoding="utf-8")
            # Its output into a file, not a pipe: Blender prints a line per frame, and a pipe
            # nobody reads until the exit fills up (64 KiB) and stalls a long render.
            with open(tmpdir / "output.log", "w+b") as output:
                # The renderer holds the job's claim too: if this process is killed
                # (SIGKILL, a node failure) the claim lasts until the renderer has gone.
                proc = subprocess.Popen(_worker_command(out, job_file), stdin=subprocess.DEVNULL,
                                        stdout=output, stderr=subprocess.STDOUT,
                                        text=True, env=dict(self.env, TMPDIR=str(tmpdir)),
                                        pass_fds=() if claim.fd is None else (claim.fd,))
            RUN.procs.add(proc)
        if not self.first_started and os.environ.get("SLURM_JOB_ID"):  # in the task's log: the scheduler's overhead
            self.first_started = True
            now = time.time()
            say(f"slurm: first renderer started {time.strftime('%Y-%m-%dT%H:%M:%S', time.gmtime(now))}"
                f".{int(now % 1 * 1000):03d}Z")
        self.running.append(_Attempt(proc, job, number, time.monotonic(), tmpdir, partial, claim))

    def _forget(self, attempt) -> None:
        with RUN.lock:
            RUN.procs.discard(attempt.proc)
            shutil.rmtree(attempt.tmpdir, ignore_errors=True)
            RUN.dirs.discard(attempt.tmpdir)
            for path in attempt.partial:
                path.unlink(missing_ok=True)
                RUN.files.discard(path)
            # Last: once released, another run may take the job and write these partial paths.
            attempt.claim.release()
            RUN.files.discard(attempt.claim.path)

    def _ended(self, attempt) -> None:
        """A renderer has exited: its messages to the log; its job done, failed or queued again."""
        proc, job = attempt.proc, attempt.job
        stderr = (attempt.tmpdir / "output.log").read_text(encoding="utf-8", errors="replace")
        with open(self.log, "a", encoding="utf-8") as f:  # Blender's messages, job by job
            f.write(f"===== {job['id']} (attempt {attempt.number}, exit {proc.returncode})\n{stderr}\n")
        took = time.monotonic() - attempt.started
        error_line = next((ln for ln in reversed(stderr.splitlines()) if ln.startswith("error:")), None)
        how = signal_name(proc.returncode) if proc.returncode < 0 else f"exit {proc.returncode}"
        status, note = "done", ""
        if proc.returncode != 0 and self.complete(job, attempt.partial[0]) and not self.complete(job):
            os.replace(attempt.partial[0], self.out / job["output"])  # died after a verified render
        if proc.returncode == 0 and self.complete(job):
            pass
        elif self.complete(job):
            note = (f" (its renderer then died with {signal_name(proc.returncode)}"
                    if proc.returncode < 0 else f" (its renderer then exited {proc.returncode}") \
                + "; the video is complete and verified, so it counts)"
        elif error_line is None and attempt.number <= RETRIES:
            tail = "\n".join(f"    | {ln}" for ln in _stderr_tail(stderr))
            say(("\n" if self.progress.tty else "")
                + f"[{self.finished}/{self.total}] {job['id']}: renderer died ({how}) after {took:.1f} s; "
                  f"retrying ({attempt.number + 1} of {RETRIES + 1}); from its stderr:\n{tail}")
            self._forget(attempt)
            self.queue.insert(0, (job, attempt.number + 1))
            return
        else:
            reason = error_line or (f"renderer died ({how}) {attempt.number} times; last stderr: "
                                    + (stderr.strip().splitlines() or ["(none)"])[-1])
            self.failed.append(f"{job['id']}: {reason}")
            status = "FAILED"
        self._forget(attempt)
        self._count(job, status, note, took)

    def _count(self, job, status: str, note: str, took: float) -> None:
        """One more job ended: the progress line, or a line of its own with the time left."""
        self.finished += 1
        self.durations.append(took)
        left = len(self.queue) + len(self.running) + len(self.busy)
        eta = (sum(self.durations) / len(self.durations)) * left / self.parallel
        if self.progress.tty and not note and status == "done":  # in place: frames done, time left
            self.progress.update(self.finished - self.already, self.pending)
        else:
            say(("\n" if self.progress.tty else "")
                + f"[{self.finished}/{self.total}] {job['id']} {status} in {took:.1f} s{note}; about {eta:.0f} s left")


def cmd_render_job(args) -> int:
    """Worker: render the one job of the JSON file ``--job`` (started by ``stimuli``)."""
    import json

    import_bpy()
    job = json.loads(Path(args.job).read_text(encoding="utf-8"))
    out = Path(args.out)
    for ext in (".mp4", ".wav"):  # an interrupted render leaves neither behind
        RUN.add_file(out / ".partial" / f"{job['id']}{ext}")
    from .. import stimuli_render

    stimuli_render.render_job(job, out)
    return 0

