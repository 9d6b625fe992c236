"""plcbf-launch under killed nodes (issue 15.4): the double integrator, one short episode per case.

For each of safety_filter / nominal_planner / simulator, the launcher's run() (in this process, its
``on_tick`` hook) SIGKILLs that child once the filter has answered KILL_AFTER_CMDS commands; the run
must end as a failure naming that process and SIGKILL, stop the other two (their pids gone), and leave
a bag that opens and holds the messages up to the kill. Then the CLI in a subprocess gets SIGTERM
mid-episode: it must stop the children, write summary.json with ``interrupted``, exit 128 + 15.
Episodes are bounded by counts, never by sleeps; the deadlines only bound a hang.
"""
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DURATION = 30.0          # simulated s: far longer than any case lets the episode run
KILL_AFTER_CMDS = 15
# messages of the killed node's topic that may still arrive after the kill was sent: those published before
# it and not yet taken by the launcher (its receive backlog: 6 at the planner's 40 Hz, 150 ms, seen under
# load); a node that went on publishing adds one per 25 ms until the launcher stops the run
IN_FLIGHT = 10
NODES = ("safety_filter", "nominal_planner", "simulator")
OWN_TOPIC = {"safety_filter": "/cmd", "nominal_planner": "/nominal_cmd", "simulator": "/state"}


def _running_node(pid: int) -> bool:
    """Whether ``pid`` is a live (not zombie) plcbf node process."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z" and b"plcbf_ros.nodes" in cmdline


def _bag_counts(out: Path) -> Counter:
    from plcbf_ros.ros.bag import read_bag

    return Counter(topic for topic, _, _, _ in read_bag(out / "run.mcap"))


def _report(summary, out: Path) -> str:
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(out.glob("*.log")))
    return f"{json.dumps(summary, indent=1)[:4000]}\n{logs}"


@pytest.fixture(scope="module", params=NODES)
def killed_run(request, tmp_path_factory, launch_domain_id):
    """run() with ``request.param`` SIGKILLed once the filter has answered KILL_AFTER_CMDS commands."""
    from plcbf_ros.launch.cli import run

    victim = request.param
    out = tmp_path_factory.mktemp(f"kill_{victim}") / "run"
    at_kill = {}

    def on_tick(procs, received, sim_time_s):
        if not at_kill and received.get("/cmd", 0) >= KILL_AFTER_CMDS:
            at_kill.update(received, pid=procs[victim][0].pid, sim_time_s=sim_time_s)
            os.kill(at_kill["pid"], signal.SIGKILL)

    with pytest.MonkeyPatch.context() as mp:       # run() exports the domain to this process: restore it
        mp.setenv("ROS_DOMAIN_ID", str(launch_domain_id))
        mp.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        summary = run("double_integrator", out, DURATION, rate_factor=2.0, domain_id=launch_domain_id, quiet=True,
                      on_tick=on_tick)
    return {"victim": victim, "summary": summary, "out": out, "at_kill": at_kill, "report": _report(summary, out)}


def test_the_failure_names_the_killed_process_and_signal(killed_run):
    from plcbf_ros.launch.cli import EXIT_FAILED, exit_status
    from plcbf_ros.launch.report import summary_lines

    s, victim, at_kill = killed_run["summary"], killed_run["victim"], killed_run["at_kill"]
    assert at_kill, killed_run["report"]             # the episode ran far enough to kill it
    f = s["failure"]
    assert f is not None and f["process"] == victim and f["signal"] == "SIGKILL" and f["exit_code"] is None, \
        killed_run["report"]
    assert f["phase"] == "episode" and f["log"] == str(killed_run["out"] / f"{victim}.log")
    assert Path(f["log"]).is_file()
    assert f["episode_time_s"] >= at_kill["sim_time_s"] and f["commands_answered"] >= KILL_AFTER_CMDS
    assert s["error"] == f["message"] and f"{victim} killed by SIGKILL" in f["message"]
    assert s["interrupted"] is False
    assert exit_status(s) == EXIT_FAILED
    assert f"FAILED: {victim} killed by SIGKILL" in "\n".join(summary_lines(s))
    if victim == "simulator":          # it died without its summary: no verdict on the episode
        assert s["collided"] is None and not (killed_run["out"] / "sim_summary.json").exists()
    json.loads((killed_run["out"] / "summary.json").read_text())      # written, and valid JSON


def test_the_other_children_are_stopped_and_gone(killed_run):
    s, victim = killed_run["summary"], killed_run["victim"]
    assert set(s["pids"]) == set(NODES) and s["pids"][victim] == killed_run["at_kill"]["pid"]
    assert not [n for n, pid in s["pids"].items() if _running_node(pid)], killed_run["report"]     # no orphans
    assert s["exit_codes"][victim] == -signal.SIGKILL, killed_run["report"]
    others = [n for n in NODES if n != victim]
    assert all(s["exit_codes"][n] == 0 for n in others), s["exit_codes"]      # SIGINT: a clean exit


def test_the_bag_is_readable_up_to_the_kill(killed_run):
    s, victim, at_kill = killed_run["summary"], killed_run["victim"], killed_run["at_kill"]
    counts = _bag_counts(killed_run["out"])
    for topic, n in s["messages_written"].items():
        assert counts[topic] == n, topic
    for topic in ("/state", "/nominal_cmd", "/cmd", "/diagnostics"):
        assert counts[topic] >= at_kill[topic], topic           # everything received before the kill
    own = OWN_TOPIC[victim]
    assert counts[own] <= at_kill[own] + IN_FLIGHT, (own, counts[own], at_kill[own])    # and it stopped there


def _launch_cli(out: Path, domain_id: int):
    """The launcher CLI in a subprocess; returns (Popen, queue of its output lines, lines seen) once the
    filter has answered KILL_AFTER_CMDS commands (its progress lines, one a second in a pipe, count them)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "plcbf_ros.launch.cli", "double_integrator", "--duration",
                             str(DURATION), "--rate-factor", "2", "--out", str(out), "--domain-id",
                             str(domain_id)], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stdout] + [lines.put(None)], daemon=True).start()
    seen = []
    try:
        while True:
            line = lines.get(timeout=120)
            assert line is not None, "".join(seen)
            seen.append(line)
            m = re.search(r"\| cmd +(\d+) ", line)
            if m and int(m.group(1)) >= KILL_AFTER_CMDS:
                return proc, lines, seen
    except BaseException:
        proc.kill()
        proc.wait()
        raise


def _describe_live(pids, out: Path) -> str:
    """For a failure: each live node's command line, kernel state and wait channel, and the run's logs."""
    rows = []
    for pid in pids:
        if not _running_node(pid):
            continue
        proc = Path(f"/proc/{pid}")
        try:
            status = {k: v.strip() for k, _, v in (ln.partition(":") for ln in (proc / "status").read_text().splitlines())}
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ")[-120:]
            rows.append(f"{pid}: {cmd!r} state={status.get('State')} "
                        f"threads={status.get('Threads')} SigPnd={status.get('ShdPnd')} SigCgt={status.get('SigCgt')} "
                        f"wchan={(proc / 'wchan').read_text()}")
        except OSError as exc:
            rows.append(f"{pid}: {exc}")
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1200:]}" for p in sorted(out.glob("*.log")))
    return "\n".join(rows) + "\n" + logs


def _children(pid: int) -> list:
    """pids of the live plcbf node processes whose parent is ``pid``."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid and _running_node(int(stat.parent.name)):
            kids.append(int(stat.parent.name))
    return kids


def test_sigterm_to_the_launcher_stops_the_children_and_writes_the_summary(tmp_path, launch_domain_id):
    out = tmp_path / "run"
    proc, lines, seen = _launch_cli(out, launch_domain_id)
    try:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM, "".join(seen)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    while (line := lines.get(timeout=10)) is not None:
        seen.append(line)
    text = "".join(seen)
    assert "interrupted by SIGTERM" in text, text
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and s["interrupted_by"] == "SIGTERM" and s["failure"] is None, text
    assert set(s["exit_codes"]) == set(NODES) and all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert not [n for n, pid in s["pids"].items() if _running_node(pid)]
    counts = _bag_counts(out)
    assert counts["/cmd"] >= KILL_AFTER_CMDS and counts["/cmd"] == s["messages_written"]["/cmd"]
    assert (out / "run.png").is_file()


def test_sigkill_of_the_launcher_takes_its_children_and_leaves_a_recoverable_bag(tmp_path, launch_domain_id):
    """Nothing of the launcher runs after a SIGKILL: the children must still go (parent-death signal), and
    run.mcap, flushed every 0.5 s, must read up to a recent flush with recover=True."""
    from plcbf_ros.ros.bag import BagError, read_bag

    out = tmp_path / "run"
    proc, lines, seen = _launch_cli(out, launch_domain_id)
    while "| cmd" not in (line := lines.get(timeout=60) or "| cmd"):    # one more progress line: 1 s later
        seen.append(line)
    kids = _children(proc.pid)
    try:
        assert len(kids) == 3, (kids, "".join(seen))
        proc.kill()
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30.0          # they get SIGTERM and stop, or end themselves 5 s later
        while [k for k in kids if _running_node(k)] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [k for k in kids if _running_node(k)], ("children outlived the killed launcher",
                                                            _describe_live(kids, out))
    finally:
        for k in kids:
            if _running_node(k):
                os.kill(k, signal.SIGKILL)
    assert not (out / "summary.json").exists()
    with pytest.raises(BagError, match="recover=True"):
        list(read_bag(out / "run.mcap"))
    counts = Counter(topic for topic, _, _, _ in read_bag(out / "run.mcap", recover=True))
    # KILL_AFTER_CMDS answers had been received a progress line (1 s) or more before the kill: flushed.
    assert counts["/cmd"] >= KILL_AFTER_CMDS - 5 and counts["/state"] >= counts["/cmd"] // 2, counts


# ---------------------------------------------------------------- the rules, on plain processes (no ROS)

def _finished(out: Path, code: str, sig=None):
    """A stand-in child that ran ``code`` and has exited (killed by ``sig`` if given)."""
    p = subprocess.Popen([sys.executable, "-c", code])
    if sig is not None:
        p.send_signal(sig)
    p.wait(timeout=30)
    return p, open(out / "child.log", "w")


def test_check_nodes_fails_a_simulator_that_exits_without_its_summary(tmp_path):
    from plcbf_ros.launch.children import NodeFailure, check_nodes

    sim_summary = tmp_path / "sim_summary.json"
    procs = {"simulator": _finished(tmp_path, "pass")}            # code 0, but no summary: not an episode end
    with pytest.raises(NodeFailure) as err:
        check_nodes(procs, tmp_path, sim_summary)
    rec = err.value.record()
    assert rec["process"] == "simulator" and rec["exit_code"] == 0 and rec["signal"] is None
    assert "before it wrote sim_summary.json" in rec["message"] and rec["log"] == str(tmp_path / "simulator.log")
    sim_summary.write_text("{}")
    check_nodes(procs, tmp_path, sim_summary)                     # with it: the episode is over
    procs = {"safety_filter": _finished(tmp_path, "import time; time.sleep(30)", signal.SIGKILL)}
    with pytest.raises(NodeFailure) as err:                       # a filter may never exit on its own
        check_nodes(procs, tmp_path, sim_summary)
    assert err.value.record()["signal"] == "SIGKILL" and err.value.record()["exit_code"] is None


def _deliver(sig) -> None:
    os.kill(os.getpid(), sig)
    for _ in range(1000):          # the handler runs between bytecodes of the main thread
        pass


def test_the_first_signal_interrupts_and_a_signal_during_the_clean_up_is_only_noted():
    from plcbf_ros.launch.children import Interrupted, signals_interrupt

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with signals_interrupt() as (disarm, seen):
        with pytest.raises(Interrupted) as err:
            _deliver(signal.SIGTERM)
        assert err.value.signum == signal.SIGTERM and str(err.value) == "SIGTERM"
        _deliver(signal.SIGINT)                  # a second one: noted, nothing raised
    assert seen == ["SIGTERM", "SIGINT"]
    with signals_interrupt() as (disarm, seen):
        disarm()                                 # the clean-up has begun before any signal
        _deliver(signal.SIGTERM)
    assert seen == ["SIGTERM"]
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


def test_a_signal_inside_signals_held_interrupts_at_the_end_of_the_block():
    from plcbf_ros.launch.children import Interrupted, signals_held, signals_interrupt

    done = []
    with signals_interrupt() as (disarm, seen):
        with pytest.raises(Interrupted) as err:
            with signals_held():
                with signals_held():                 # nested: the outer block's end raises
                    _deliver(signal.SIGTERM)
                    done.append("inner")
                done.append("outer")
        assert done == ["inner", "outer"] and str(err.value) == "SIGTERM" and seen == ["SIGTERM"]
        with signals_held():                         # nothing pending any more
            pass
    with signals_interrupt() as (disarm, seen):
        with signals_held():
            _deliver(signal.SIGINT)
            disarm()                                 # the clean-up began: the waiting signal is dropped
        assert seen == ["SIGINT"]


def test_a_signal_during_the_recorders_flush_waits_for_the_flush(monkeypatch, tmp_path):
    """The launcher's turn writes and flushes the bag. A SIGTERM that arrives while the writer compresses
    the chunk it has already taken from its buffer must not abort the flush: every counted message must
    be in the file (an exception there loses the whole chunk)."""
    import types

    import mcap.writer
    import rclpy

    from plcbf_ros.launch import cli
    from plcbf_ros.launch.children import Interrupted, signals_interrupt
    from plcbf_ros.ros.bag import BagWriter, read_bag

    bag = BagWriter(tmp_path / "b.mcap", compression="zstd")
    bag.add_topic("/cmd", "std_msgs/msg/Float64")
    real_compress = mcap.writer.zstandard.compress

    def compress_hit_by_a_signal(data):
        _deliver(signal.SIGTERM)                     # the handler runs here, inside the chunk's finish
        return real_compress(data)

    monkeypatch.setattr(mcap.writer, "zstandard", types.SimpleNamespace(compress=compress_hit_by_a_signal))
    monkeypatch.setattr(rclpy, "spin_once", lambda node, timeout_sec=None: [
        bag.write("/cmd", b"\x00\x01\x00\x00" + bytes(8), 1000 + i) for i in range(5)])
    session = types.SimpleNamespace(rec=types.SimpleNamespace(bag=bag), _flushed=-1e9, procs={},
                                    out=tmp_path, sim_path=tmp_path / "sim_summary.json")
    with signals_interrupt():
        with pytest.raises(Interrupted):
            cli._Session.spin(session, 0.0)
    monkeypatch.setattr(mcap.writer, "zstandard", types.SimpleNamespace(compress=real_compress))
    bag.close()
    assert bag.counts["/cmd"] == 5
    assert [t for t, _, _, _ in read_bag(tmp_path / "b.mcap")] == ["/cmd"] * 5


def _live(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


# A child of the stand-in launcher below that ignores its parent-death SIGTERM (a node stuck in a
# callback or its shutdown) and only has init_or_report's watchdog to end it.
_DEAF_CHILD = """import signal, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
from plcbf_ros.nodes.orphan import exit_when_orphaned
exit_when_orphaned(grace_s=1.0)
print("ready", flush=True)
time.sleep(120)
"""
_LAUNCHER = """import sys, time
from plcbf_ros.launch.children import spawn
p = spawn(["-c", sys.argv[1]], None, open(sys.argv[2], "w"))
print(p.pid, flush=True)
time.sleep(120)
"""


def test_a_child_that_ignores_sigterm_still_exits_after_the_launcher_is_killed(tmp_path):
    log = tmp_path / "child.log"
    launcher = subprocess.Popen([sys.executable, "-c", _LAUNCHER, _DEAF_CHILD, str(log)], stdout=subprocess.PIPE,
                                text=True, cwd=REPO)
    child = None
    try:
        child = int(launcher.stdout.readline())
        deadline = time.monotonic() + 60.0
        while "ready" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "ready" in log.read_text(), log.read_text()
        launcher.kill()
        launcher.wait(timeout=30)
        time.sleep(0.5)
        assert _live(child), "the child should outlive the SIGTERM it ignores for the grace period"
        deadline = time.monotonic() + 30.0
        while _live(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _live(child), log.read_text()
        assert "the launcher (pid" in log.read_text() and "exiting" in log.read_text()
    finally:
        if launcher.poll() is None:
            launcher.kill()
        if child is not None and _live(child):
            os.kill(child, signal.SIGKILL)
