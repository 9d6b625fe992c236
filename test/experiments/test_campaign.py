"""Evaluation campaigns (plcbf_ros/experiments/campaign.py): the local pool and Ray give the same trials, results
stream to trials.jsonl so a killed run resumes without redoing finished trials, and on Ray a worker
that dies costs only its trial (retried once, then reported).

One short highway campaign (PL-CBF, lane-keeping nominal, 3 layouts x 5 steps) run as the CLI runs:
a clean pool run is the reference; a pool run killed after its first trial and resumed must end
with the same files; a run on a real local Ray cluster (``ray start --head`` on 127.0.0.1, stopped
at the end) with the test hook crashing trial 1 once and trial 2 always must reproduce trials 0-1
field by field and report trial 2 as failed.
"""
import json
import re
import os
import secrets
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from plcbf_ros.experiments.campaign import TEST_HOOK_ENV, JobFailure, TrialStream, engine_from_args, ray_init_kwargs

REPO = Path(__file__).resolve().parents[2]
ARGS = ["highway", "--trials", "3", "--steps", "5", "--methods", "PL-CBF", "--planner", "lane_keep"]
JOBS = [["PL-CBF", "library", t, 0, 10.0, 5] for t in range(3)]


def _env(hook=None, **extra):
    env = dict(os.environ)
    env.pop(TEST_HOOK_ENV, None)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    if hook is not None:
        env[TEST_HOOK_ENV] = json.dumps(hook)
    return env | extra


def _cli(out, *extra, hook=None, env=None):
    """plcbf-eval in a subprocess (stdout a pipe, not a terminal)."""
    return subprocess.Popen([sys.executable, "-m", "plcbf_ros.experiments.cli", *ARGS, "--out", str(out), *extra],
                            cwd=REPO, env=_env(hook, **(env or {})), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _finish(proc, timeout=180):
    text, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, text[-3000:]
    return text


def _lines(path):
    return [json.loads(ln) for ln in Path(path).read_text().splitlines() if ln.strip()]


def _no_time(md: str) -> str:
    """results.md without the measured-time column (everything else must match exactly)."""
    out, col = [], None
    for ln in md.splitlines():
        cells = ln.split("|")
        if ln.startswith("| Algorithm"):
            col = next(i for i, c in enumerate(cells) if "Time p50" in c)
        if col is not None and ln.startswith("|"):
            cells[col] = ""
        out.append("|".join(cells))
    return "\n".join(out)


def _untimed(rows):
    return [{k: v for k, v in r.items() if not k.startswith("ms_")} for r in rows]


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean")
    text = _finish(_cli(out))
    return out, text


def test_clean_run_streams_every_trial_and_prints_progress_lines(clean_run):
    out, text = clean_run
    assert [r["job"] for r in _lines(out / "trials.jsonl")] == JOBS      # workers 1: in job order
    progress = [ln for ln in text.splitlines() if ln.startswith("  [")]
    # stdout is not a terminal: one newline-terminated line per trial, done / failed / ETA
    assert [ln.split("]")[0].strip() for ln in progress] == ["[   1/3", "[   2/3", "[   3/3"], text
    assert all(" crashed 0 ETA " in ln for ln in progress) and "\r" not in text
    assert progress[-1].split(" ETA ")[1].startswith("0m00s")
    rows = json.loads((out / "results.json").read_text())
    assert rows[0]["trials"] == 3 and rows[0]["errors"] == 0


def test_resume_after_kill_runs_only_the_unfinished_trials(clean_run, tmp_path):
    ref, _ = clean_run
    out = tmp_path / "run"
    # 0.5 s before each job, so that the run is still busy when its first trial lands in the stream
    proc = _cli(out, hook={"log": str(tmp_path / "first.log"), "sleep": 0.5})
    stream = out / "trials.jsonl"
    deadline = time.time() + 150
    while proc.poll() is None and time.time() < deadline:
        if stream.exists() and stream.read_text().count("\n") >= 1:
            break
        time.sleep(0.02)
    proc.kill()                                                   # SIGKILL: no cleanup in the child
    proc.communicate(timeout=30)
    finished = [r["job"] for r in _lines(stream)]
    assert 1 <= len(finished) < len(JOBS), finished
    assert not (out / "results.json").exists()

    text = _finish(_cli(out, "--resume", hook={"log": str(tmp_path / "resume.log")}))
    assert f"resumed {len(finished)} finished trial(s)" in text
    rerun = _lines(tmp_path / "resume.log")
    assert sorted(map(tuple, rerun)) == sorted(tuple(j) for j in JOBS if j not in finished)   # each once
    assert sorted(map(tuple, (r["job"] for r in _lines(stream)))) == sorted(map(tuple, JOBS))
    # the final files are those of the uninterrupted run (measured times aside)
    assert json.loads((out / "trials.json").read_text()) == json.loads((ref / "trials.json").read_text())
    assert _untimed(json.loads((out / "results.json").read_text())) == \
        _untimed(json.loads((ref / "results.json").read_text()))
    assert _no_time((out / "results.md").read_text()) == _no_time((ref / "results.md").read_text())


def test_stream_drops_a_torn_record_and_reruns_failed_jobs(tmp_path):
    from plcbf_ros.experiments.highway.evaluate import TrialResult

    path = tmp_path / "trials.jsonl"
    s = TrialStream(path, TrialResult)
    r = TrialResult("PL-CBF", "library", 0, 10.0, None, 0, 0, 5, [1.0, 2.5], 3.25, 12.5)
    s.write(JOBS[0], r)
    s.write(JOBS[1], JobFailure(tuple(JOBS[1]), "WorkerCrashedError: died", 2))
    s.close()
    with open(path, "a") as f:
        f.write('{"job": ["PL-CBF", "library", 2, 0, 10.0, 5], "resu')     # killed mid-write
    s = TrialStream(path, TrialResult, resume=True)
    assert list(s.done.values()) == [r]                      # the failed job is not "done": it runs again
    s.write(JOBS[2], r)
    s.close()
    assert [rec["job"] for rec in _lines(path)] == JOBS      # the torn line is gone, the new record intact
    TrialStream(path, TrialResult).close()                  # no --resume: a fresh stream
    assert path.read_text() == ""


def test_ray_arguments():
    import argparse

    assert engine_from_args(argparse.Namespace(ray=False, ray_address=None, workers=2)) is None
    eng = engine_from_args(argparse.Namespace(ray=False, ray_address="10.0.0.1:6379", workers=None))
    assert (eng.address, eng.workers) == ("10.0.0.1:6379", None)
    kw = ray_init_kwargs(None, 3)
    assert kw["num_cpus"] == 3 and kw["include_dashboard"] is False and "address" not in kw
    assert ray_init_kwargs(None, None)["num_cpus"] == os.cpu_count()
    kw = ray_init_kwargs("10.0.0.1:6379", 4)
    assert kw["address"] == "10.0.0.1:6379" and "num_cpus" not in kw


@pytest.fixture(scope="module")
def ray_cluster():
    """A real Ray head on 127.0.0.1 (2 CPUs, its own auth token), `ray stop --force` at the end."""
    import ray  # noqa: F401  (a dependency in requirements.txt: its absence fails here, it is never skipped)
    ray_bin = str(Path(sys.executable).with_name("ray"))
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    token = {"RAY_AUTH_TOKEN": secrets.token_hex(32)}    # recent Ray requires a token shared by the cluster
    try:
        started = subprocess.run([ray_bin, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                                  "--num-cpus", "2", "--include-dashboard=false", "--disable-usage-stats"],
                                 env=_env(**token), capture_output=True, text=True, timeout=180)
        assert started.returncode == 0, started.stdout[-2000:] + started.stderr[-2000:]
        yield f"127.0.0.1:{port}", token
    finally:
        subprocess.run([ray_bin, "stop", "--force"], env=_env(**token), capture_output=True, timeout=180)


def test_ray_cluster_same_trials_as_the_pool_and_a_dead_worker_costs_its_trial(ray_cluster, clean_run, tmp_path):
    address, token = ray_cluster
    ref, _ = clean_run
    out = tmp_path / "ray"
    hook = {"crash": {"1": "once", "2": "always"}, "marker": str(tmp_path / "marker"), "log": str(tmp_path / "log")}
    text = _finish(_cli(out, "--ray-address", address, hook=hook, env=token))
    assert f"Ray cluster {address}" in text.splitlines()[0]
    # trial 0 ran once, trial 1 died once and was retried, trial 2 died on both attempts
    assert sorted(r[2] for r in _lines(tmp_path / "log")) == [0, 1, 1, 2, 2]
    trials = json.loads((out / "trials.json").read_text())
    expected = json.loads((ref / "trials.json").read_text())
    assert len(trials) == 3
    for got, want in zip(trials[:2], expected[:2]):             # same seeds, same trials, field by field
        assert got.keys() == want.keys()
        for k in want:
            assert got[k] == want[k], (k, got[k], want[k])
    failed = trials[2]
    assert (failed["trial"], failed["attempts"]) == (2, 2) and "WorkerCrashedError" in failed["error"], failed
    # the stream holds the results with their timings; same fields as the pool's besides the times
    ray_recs = {r["job"][2]: r for r in _lines(out / "trials.jsonl")}
    pool_recs = {r["job"][2]: r for r in _lines(ref / "trials.jsonl")}
    for t in (0, 1):
        assert ray_recs[t]["result"] | {"ms": None} == pool_recs[t]["result"] | {"ms": None}
        assert len(ray_recs[t]["result"]["ms"]) == len(pool_recs[t]["result"]["ms"])
    assert ray_recs[2]["attempts"] == 2 and "result" not in ray_recs[2]
    (row,) = json.loads((out / "results.json").read_text())
    assert (row["trials"], row["errors"], row["failures"]) == (2, 1, 0)
    assert "1 trial(s) failed to run" in (out / "results.md").read_text()
    # the raylet's own stderr (a dead worker's report) can end without a newline right before a progress
    # line, so the entries are found anywhere in the text, not only at line starts
    progress = re.findall(r"  \[ *(\d+)/3\] crashed (\d+) ETA (\d+m\d+s)", text)
    assert [p[0] for p in progress] == ["1", "2", "3"] and progress[-1][1:] == ("1", "0m00s"), text
