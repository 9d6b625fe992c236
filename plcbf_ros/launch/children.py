"""plcbf-launch's child processes: started in their own sessions, watched while the episode runs,
stopped in order, and what to report when one of them dies.

``check_nodes`` raises ``NodeFailure`` when a child has exited while the episode still needs it: a
filter or planner that exits at any time before it is stopped, a simulator that exits before it has
written its summary (an episode it did not finish, not one that ended normally). ``signals_interrupt``
turns SIGINT and SIGTERM to the launcher into ``Interrupted`` (main thread only), once: a second
signal during the clean-up is noted and does not abort it. Inside ``signals_held()`` (the recorder's
turn: its bag writes and flushes) the interruption waits for the end of the block, so a signal never
leaves the bag with a chunk taken from the writer and not yet written.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

from ..nodes.orphan import LAUNCHER_PID_ENV

NODE_MODULES = {"simulator": "plcbf_ros.nodes.simulator", "nominal_planner": "plcbf_ros.nodes.nominal_planner",
                "safety_filter": "plcbf_ros.nodes.safety_filter"}

# The filter first, while its inputs still flow: stopping the planner (or the simulator) first made the
# filter log a stale nominal (ERROR) in its last moments, a false alarm at the end of every demo.
STOP_ORDER = ("safety_filter", "nominal_planner", "planner", "simulator")


def log_path(out: Path, name: str) -> Path:
    return out / f"{name}.log"


def start_node(name, args, env, out: Path):
    """``python -m <node module> --ros-args <args>`` in its own session, output to out/<name>.log.
    Returns (Popen, open log file)."""
    log = open(log_path(out, name), "w")
    return spawn(["-m", NODE_MODULES[name], "--ros-args", *args], env, log), log


def start_command(name, argv, env, out: Path):
    """A user's program (``argv``, e.g. their planner) as a child like the nodes: own session, output to
    out/<name>.log, SIGTERM when the launcher dies. Returns (Popen, open log file); a program that cannot
    be started raises NodeFailure."""
    log = open(log_path(out, name), "w")
    try:
        return spawn_command(list(argv), env, log), log
    except OSError as exc:
        log.close()
        raise NodeFailure(name, f"{name} could not start {argv[0]!r}: {exc}", None, log_path(out, name)) from exc


# Run first in the child: its parent-death signal (Linux prctl PR_SET_PDEATHSIG: SIGTERM when the launcher
# dies, even by SIGKILL; the children run in their own sessions, so nothing else would stop them; kept
# across exec), then exec the child's program (Python and a node module, or a user's planner) with the
# launcher's pid in the environment (a node that has not stopped some seconds after the launcher died
# exits: nodes/orphan.exit_when_orphaned). Setting it here rather than in a preexec_fn keeps the launcher
# from fork()ing: with a preexec_fn, subprocess must fork and run Python in the child, in a process where
# JAX's threads run (JAX warns "os.fork() was called ... will likely lead to a deadlock"); without one it
# starts the child by vfork + exec, with no Python code between them.
_CHILD_PRELUDE = """import ctypes, os, signal, sys
try:
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)
except (OSError, AttributeError):
    pass
if os.getppid() != int(sys.argv[1]):
    sys.exit(143)
os.environ["%s"] = sys.argv[1]
os.execvp(sys.argv[2], sys.argv[2:])
""" % LAUNCHER_PID_ENV


def spawn(python_args: list, env, log) -> subprocess.Popen:
    """``python <python_args>`` in its own session, stdout and stderr to ``log``, that gets SIGTERM when this
    process dies (_CHILD_PRELUDE; it exits at once with 143 if this process died before it could ask).
    Started without fork() from Python (no preexec_fn): safe in a process that has imported JAX."""
    return spawn_command([sys.executable, *python_args], env, log)


def spawn_command(argv: list, env, log) -> subprocess.Popen:
    """``argv`` (its program looked up on PATH) started as ``spawn`` starts Python. A program that does
    not exist raises FileNotFoundError here, not as an exit code of the prelude."""
    import shutil

    if shutil.which(argv[0], path=(env or os.environ).get("PATH")) is None:
        raise FileNotFoundError(f"no such program: {argv[0]}")
    cmd = [sys.executable, "-c", _CHILD_PRELUDE, str(os.getpid()), *argv]
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def _signal_group(pid: int, sig) -> None:
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:        # already gone (and its group with it)
        pass


def stop_nodes(procs: dict, timeout: float = 8.0) -> dict:
    """SIGINT each live process in STOP_ORDER and wait for it before the next (SIGKILL after ``timeout``);
    a process that is already dead is only reaped. Returns {name: returncode} (negative: killed by that
    signal)."""
    for name in sorted(procs, key=lambda n: STOP_ORDER.index(n) if n in STOP_ORDER else len(STOP_ORDER)):
        p, log = procs[name]
        if p.poll() is None:
            _signal_group(p.pid, signal.SIGINT)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            _signal_group(p.pid, signal.SIGKILL)
            p.wait()
        log.close()
    return {n: p.returncode for n, (p, _) in procs.items()}


def describe_exit(returncode) -> str:
    """'killed by SIGKILL', 'exited with code 1', 'still running' (returncode None)."""
    if returncode is None:
        return "still running"
    if returncode < 0:
        return f"killed by {signal_name(-returncode)}"
    return f"exited with code {returncode}"


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class NodeFailure(RuntimeError):
    """A child process the episode needs died, or did not become ready in time (``returncode`` None)."""

    def __init__(self, process: str, message: str, returncode=None, log=None):
        super().__init__(message)
        self.process, self.returncode, self.log = process, returncode, log

    def record(self) -> dict:
        """The summary's view: process, exit_code (None when killed by a signal or still running), signal
        (its name, None unless killed by one), message and log file."""
        rc = self.returncode
        return {"process": self.process, "exit_code": rc if rc is not None and rc >= 0 else None,
                "signal": signal_name(-rc) if rc is not None and rc < 0 else None, "message": str(self),
                "log": None if self.log is None else str(self.log)}


def check_nodes(procs: dict, out: Path, sim_summary: Path) -> None:
    """Raise NodeFailure for the first child that has exited while the episode needs it. The simulator
    may exit once it has written ``sim_summary`` (the end of the episode); without it, its exit, even
    with code 0, is a failure."""
    for name, (p, _) in procs.items():
        rc = p.poll()
        if rc is None or (name == "simulator" and sim_summary.exists()):
            continue
        what = f"{name} {describe_exit(rc)}"
        if name == "simulator":
            what += f" before it wrote {sim_summary.name} (the episode did not finish)"
        raise NodeFailure(name, f"{what}; see {log_path(out, name)}", rc, log_path(out, name))


def not_ready(name: str, out: Path, what: str, waited_s: float) -> NodeFailure:
    """A child that is alive but did not become ready within ``waited_s``."""
    return NodeFailure(name, f"{name} {what} within {waited_s:.0f} s; see {log_path(out, name)}", None,
                       log_path(out, name))


class Interrupted(Exception):
    """The launcher received SIGINT or SIGTERM."""

    def __init__(self, signum: int):
        super().__init__(signal_name(signum))
        self.signum = signum


class _Gate:
    """Process-wide (signals are): how many ``signals_held`` blocks are open, the signal that waits."""
    held = 0
    pending = None


@contextlib.contextmanager
def signals_held():
    """Defer the Interrupted of ``signals_interrupt`` to the end of this block (nestable). For code that
    must not stop half-way: a bag write or flush takes the chunk in progress from the writer before it
    writes it, and an exception between the two loses every message of that chunk."""
    _Gate.held += 1
    try:
        yield
    finally:
        _Gate.held -= 1
    if _Gate.held == 0 and _Gate.pending is not None:
        signum, _Gate.pending = _Gate.pending, None
        raise Interrupted(signum)


@contextlib.contextmanager
def signals_interrupt(signums=(signal.SIGINT, signal.SIGTERM)):
    """While active (main thread only; elsewhere a no-op), the first of ``signums`` raises Interrupted,
    at once or, inside ``signals_held()``, at the end of that block; ``disarm()`` (the yielded function)
    makes later ones only noted in ``seen`` (the clean-up must run to its end). The previous handlers
    are restored on exit. Yields (disarm, seen)."""
    seen: list = []
    armed = [threading.current_thread() is threading.main_thread()]

    def disarm():
        armed[0] = False
        _Gate.pending = None

    if not armed[0]:
        yield disarm, seen
        return

    def handler(signum, frame):
        seen.append(signal_name(signum))
        if armed[0]:
            armed[0] = False
            if _Gate.held:
                _Gate.pending = signum
            else:
                raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in signums}
    try:
        yield disarm, seen
    finally:
        _Gate.pending = None
        for s, h in previous.items():
            signal.signal(s, h)
