"""Run evaluation jobs: in this process, in a pool of spawned worker processes (JAX is not fork-safe,
the default), or as tasks on a Ray cluster (``RayEngine``: ``plcbf-eval ... --ray [--ray-address]``).

Every engine gives the same per-trial results for the same jobs: a job is a tuple that seeds its
own trial, and a worker initialises like the pool's initializer (x64, CPU runtime, per-process
filter cache) before its first job. ``run_jobs`` returns the results in the order of ``jobs``.

Campaign features, for every engine:
  * ``TrialStream``: each finished trial is appended to a JSON-lines file (``trials.jsonl``) and
    flushed, so that an interrupted campaign resumes (``--resume``) without redoing finished trials.
  * ``Progress``: one line with trials done / failed / ETA (rewritten in place on a terminal,
    one line per trial otherwise).
  * On Ray, a trial whose worker process dies (or raises) is retried once, then reported as a
    ``JobFailure`` in the results instead of ending the campaign. (The local pool has no such
    guard: a dead pool worker ends the run with an error; ``--resume`` then continues it.)

Test-only hook (tiny on purpose): the environment variable ``PLCBF_EVAL_TEST_HOOK`` of the process
that runs ``run_jobs`` holds a JSON object, passed to every job attempt in any engine:
  ``{"log": FILE}``            append one line (the job) to FILE per attempt (counts jobs executed)
  ``{"sleep": S}``             sleep S seconds before each job (makes a run slow enough to kill)
  ``{"crash": {"K": "once"|"always"}, "marker": DIR}``
                               the job of trial index K (job[2]) ends its process with os._exit(3)
                               before running: "once" only on the first attempt (a file in DIR
                               remembers it), "always" on every attempt.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import time
from pathlib import Path

TEST_HOOK_ENV = "PLCBF_EVAL_TEST_HOOK"


@dataclasses.dataclass
class JobFailure:
    """A job that did not produce a result (its worker died or it raised on every attempt)."""
    job: tuple
    error: str
    attempts: int


def job_key(job) -> str:
    """The identity of a job in the stream (its fields as JSON)."""
    return json.dumps(list(job))


def split_failures(items) -> tuple:
    """(results, failures) of run_jobs' output."""
    return [r for r in items if not isinstance(r, JobFailure)], [r for r in items if isinstance(r, JobFailure)]


def failures_markdown(failures) -> str:
    """The results.md note listing the trials without a result ('' when there are none)."""
    if not failures:
        return ""
    lst = ", ".join(f"{f.job[0]}:{f.job[1]} trial {f.job[2]}" for f in failures)
    return (f"\n{len(failures)} trial(s) failed to run (worker died or raised, tried {failures[0].attempts} "
            f"times) and are not in the table: {lst}\n")


# ---------------------------------------------------------------------------------------------- hooks
def _test_hooks() -> dict | None:
    spec = os.environ.get(TEST_HOOK_ENV)
    return json.loads(spec) if spec else None


def _apply_hooks(hooks: dict, job) -> None:
    if hooks.get("log"):
        with open(hooks["log"], "a") as f:
            f.write(job_key(job) + "\n")
    mode = (hooks.get("crash") or {}).get(str(job[2]))
    if mode == "always":
        os._exit(3)
    if mode == "once":
        marker = Path(hooks["marker"]) / f"crashed-{job[2]}"
        if not marker.exists():
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text(job_key(job))
            os._exit(3)
    if hooks.get("sleep"):
        time.sleep(float(hooks["sleep"]))


def _run_hooked(run, hooks, job):
    _apply_hooks(hooks, job)
    return run(job)


# ---------------------------------------------------------------------------------------------- stream
class TrialStream:
    """Append-only JSON-lines record of finished jobs, one object per line, flushed per trial:
    ``{"job": [...], "result": {...}}`` or ``{"job": [...], "error": "...", "attempts": n}``.

    With ``resume`` the existing records are read back (a torn last line from a kill is dropped)
    and their jobs are not run again; failed jobs are run again. Without it the file starts empty.
    """

    def __init__(self, path, result_type, resume: bool = False):
        self.path = Path(path)
        self.result_type = result_type
        self.done: dict = {}
        if resume and self.path.exists():
            raw = self.path.read_bytes()
            end = raw.rfind(b"\n") + 1           # drop a partial last record (killed mid-write)
            if end != len(raw):
                with open(self.path, "r+b") as f:
                    f.truncate(end)
            for line in raw[:end].decode().splitlines():
                if not line.strip():
                    continue
                rec = json.loads(line)
                if "result" in rec:
                    self.done[job_key(rec["job"])] = result_type(**rec["result"])
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text("")
        self._f = open(self.path, "a")

    def write(self, job, item) -> None:
        rec = {"job": list(job)}
        if isinstance(item, JobFailure):
            rec |= {"error": item.error, "attempts": item.attempts}
        else:
            rec["result"] = dataclasses.asdict(item)
        self._f.write(json.dumps(rec) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


# ---------------------------------------------------------------------------------------------- progress
def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


# Rough costs of an evaluation on the development machine (2-core AMD EPYC, 2026-12; Table I/II runs and
# plcbf-eval --trials 1): each worker traces and compiles each row's filter once, then pays per simulated step.
COST = {"highway": {"compile_s": 6.0, "step_ms": 8.0}, "quadrotor": {"compile_s": 6.0, "step_ms": 5.0}}
CRASHED_WORDS = "crashed: episodes that raised an error and gave no result (a collision is a result, not a crash)"


def estimate_s(rows: int, episodes: int, steps: int, workers: int, compile_s: float, step_ms: float) -> float:
    """Wall seconds of ``episodes`` of up to ``steps`` steps over ``rows`` filters on ``workers`` workers:
    each worker compiles each row it runs (every row, once there are more episodes than workers)."""
    w = max(1, min(int(workers), int(episodes)))
    return rows * compile_s + episodes * steps * step_ms * 1e-3 / w


def plan_lines(scenario: str, rows: list, episodes: int, steps: int, workers: int, which: str) -> list:
    """The row plan plcbf-eval prints before it starts: the rows (``which``: where they come from), a
    rough estimate, the counters' words."""
    names = " ".join(f"{m}:{fb}" for m, fb in rows)
    c = COST[scenario]
    est = estimate_s(len(rows), episodes, steps, workers, c["compile_s"], c["step_ms"])
    return [f"  rows ({len(rows)}, {which}): {names}",
            f"  rough estimate {_fmt_s(est)}: each worker compiles each row's filter (~{c['compile_s']:g} s), then "
            f"~{c['step_ms']:g} ms a simulated step (2-core AMD EPYC, 2026-12); the ETA below is measured",
            f"  progress: [done/total], {CRASHED_WORDS}"]


class Progress:
    """``[done/total] crashed C ETA ... | <describe(last item)>``: one line, rewritten in place on a
    terminal and newline-terminated otherwise (logs, CI). ``total`` None: unknown (no ETA). Crashed:
    jobs that raised on every attempt (no result), not episodes that failed safely or not."""

    def __init__(self, total=None, describe=None, out=None):
        self.total, self.describe, self.out = total, describe, out or sys.stdout
        self.done = self.failed = self.skipped = 0
        self.t0 = time.time()
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self._width = 0

    def skip(self, n: int) -> None:
        """n jobs already finished (resumed from the stream): counted as done, not in the ETA."""
        self.skipped += n
        self.done += n
        if n:
            self._emit(f"resumed {n} finished trial(s) from the stream")

    def __call__(self, item) -> None:
        self.done += 1
        if isinstance(item, JobFailure):
            self.failed += 1
            what = f"job {list(item.job)} FAILED after {item.attempts} attempt(s): {item.error}"
        else:
            what = self.describe(item) if self.describe else ""
        self._emit(what)

    def _emit(self, what: str) -> None:
        elapsed = time.time() - self.t0
        ran = self.done - self.skipped
        if self.total is None:
            head, eta = f"[{self.done:4d}/?]", "-"
        else:
            head = f"[{self.done:4d}/{self.total}]"
            left = self.total - self.done
            eta = _fmt_s(elapsed / ran * left) if ran and left else ("0m00s" if not left else "-")
        line = f"  {head} crashed {self.failed} ETA {eta} ({elapsed:6.1f} s) | {what}"
        if self.tty:
            pad = max(0, self._width - len(line))
            self._width = len(line)
            print("\r" + line + " " * pad, end="", file=self.out, flush=True)
        else:
            print(line, file=self.out, flush=True)

    def close(self) -> None:
        if self.tty:
            print(file=self.out, flush=True)


# ---------------------------------------------------------------------------------------------- engines
_INIT_KEY = None            # (initializer, initargs) this worker process was initialised with


def _ray_task(run, initializer, initargs, hooks, job):
    """One job in a Ray worker process; the process runs ``initializer`` before its first job
    (again only if a later job brings other initargs), like a pool worker."""
    global _INIT_KEY
    if hooks:
        _apply_hooks(hooks, job)
    key = (getattr(initializer, "__module__", None), getattr(initializer, "__qualname__", None), tuple(initargs))
    if _INIT_KEY != key:
        initializer(*initargs)
        _INIT_KEY = key
    return run(job)


def ray_init_kwargs(address: str | None, workers: int | None) -> dict:
    """ray.init arguments: connect to ``address``, else start a local Ray of ``workers`` (or all) cores."""
    import logging

    kw = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": False}
    if address:
        return kw | {"address": address}
    return kw | {"num_cpus": int(workers or os.cpu_count() or 1)}


class RayEngine:
    """Jobs as Ray tasks (1 CPU each, at most ``workers`` in flight: default the cluster's CPUs).
    A task whose worker dies or raises is retried once (``max_retries=1``), then reported."""

    retries = 1

    def __init__(self, address: str | None = None, workers: int | None = None):
        self.address, self.workers = address, workers

    def describe(self) -> str:
        return f"Ray cluster {self.address}" if self.address else f"local Ray ({self.workers or os.cpu_count()} CPUs)"

    def run(self, run, jobs, initializer, initargs, hooks, on_done) -> None:
        import ray

        started = not ray.is_initialized()
        if started:
            ray.init(**ray_init_kwargs(self.address, self.workers))
        try:
            task = ray.remote(num_cpus=1, max_retries=self.retries, retry_exceptions=True)(_ray_task)
            window = self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
            queue = list(jobs)[::-1]
            pending = {}
            while queue or pending:
                while queue and len(pending) < window:
                    job = queue.pop()
                    pending[task.remote(run, initializer, initargs, hooks, job)] = job
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    job = pending.pop(ref)
                    try:
                        item = ray.get(ref)
                    except ray.exceptions.RayError as e:
                        msg = str(e).strip().splitlines()
                        item = JobFailure(tuple(job), f"{type(e).__name__}: {msg[0] if msg else ''}"[:300],
                                          1 + self.retries)
                    on_done(job, item)
        finally:
            if started:
                ray.shutdown()


def engine_from_args(args):
    """None (the local pool) or a RayEngine from ``--ray`` / ``--ray-address``."""
    address = getattr(args, "ray_address", None)
    if address or getattr(args, "ray", False):
        return RayEngine(address, getattr(args, "workers", None))
    return None


def run_jobs(run, jobs, initializer, initargs, workers: int, progress=None, *, sort_key=None,
             engine=None, stream: TrialStream | None = None) -> list:
    """results of run(job) for every job, in the order of ``jobs``; progress(result) after each.

    ``engine`` None: this process (workers <= 1) or a spawn pool of ``workers`` processes, the jobs
    sent in ``sort_key`` order (so that a worker reuses the filters it compiled). A RayEngine: Ray
    tasks in the same order; failed jobs come back as JobFailure. ``stream``: jobs it already holds
    are not run again (their stored results are returned), every new result is appended to it.
    """
    jobs = [tuple(j) for j in jobs]
    keys = [job_key(j) for j in jobs]
    out: dict = {}
    if stream is not None:
        out = {k: stream.done[k] for k in keys if k in stream.done}
        if progress is not None and hasattr(progress, "skip"):
            progress.skip(len(out))
    todo = [j for j, k in zip(jobs, keys) if k not in out]
    if sort_key is not None:
        todo = sorted(todo, key=sort_key)
    hooks = _test_hooks()

    def on_done(job, item):
        out[job_key(job)] = item
        if stream is not None:
            stream.write(job, item)
        if progress is not None:
            progress(item)

    if not todo:
        pass
    elif engine is not None:
        engine.run(run, todo, initializer, initargs, hooks, on_done)
    else:
        fn = functools.partial(_run_hooked, run, hooks) if hooks else run
        if workers <= 1:
            initializer(*initargs)
            for job in todo:
                on_done(job, fn(job))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed
            from concurrent.futures.process import BrokenProcessPool

            # ProcessPoolExecutor, not multiprocessing.Pool: a worker that dies breaks it (an error)
            # instead of leaving its job unanswered forever; jobs are handed out in submission order
            pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=initializer,
                                       initargs=initargs)
            try:
                futures = {pool.submit(fn, job): job for job in todo}
                for fut in as_completed(futures):
                    on_done(futures[fut], fut.result())
            except BrokenProcessPool as e:
                raise RuntimeError(f"a pool worker died ({e}); the trials finished so far are in the stream "
                                   "(rerun with --resume), or use --ray, which retries a lost trial") from e
            except BaseException:
                # Ctrl-C or an error here: drop the queued jobs and stop the workers now (as Pool.terminate)
                procs = list((getattr(pool, "_processes", None) or {}).values())
                pool.shutdown(wait=False, cancel_futures=True)
                for proc in procs:
                    proc.terminate()
                raise
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    return [out[k] for k in keys]
