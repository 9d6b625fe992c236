"""The closed-loop demo beside busy processes: does the filter keep the robot safe when it gets less CPU?

    .venv/bin/python bench/demo_under_load.py [--scenario quadrotor] [--runs 10] [--hogs 2]
                                              [--duration S] [--params FILE] [--out DIR]

Starts ``--hogs`` busy loops (one process each, a pure-Python ``while True``: on a 2-core machine two of
them take both cores from everything else at equal priority), then runs ``plcbf-launch SCENARIO`` (the
``make demo`` command: simulator, nominal planner and safety filter as separate processes) ``--runs``
times one after the other, each with its own output folder and DDS domain, and stops the hogs. Per run it
reads the launcher's summary.json: collision and minimum clearance, goal, the deadline misses, the
periods without a command, the longest gap between commands, the stalls, the commands whose status
was not ok (fallbacks and uncertified steps) and the simulator's command timeouts. Prints a Markdown
table and a totals line, writes both with the raw summaries to OUT/under_load.json.

The machine and its load are part of the result: the table header names the CPU and the hogs.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DURATION = {"double_integrator": 40.0, "highway": 14.0, "quadrotor": 17.5}     # `make demo`'s


def start_hogs(count: int) -> list:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]


def stop(procs) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def run_once(scenario: str, duration: float, out: Path, params, domain_id: int) -> dict:
    cmd = [sys.executable, "-m", "plcbf_ros.launch", scenario, "--duration", str(duration), "--out", str(out),
           "--domain-id", str(domain_id)]
    if params:
        cmd += ["--params", str(params)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    summary_path = out / "summary.json"
    s = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    return {"exit": proc.returncode, "wall_s": round(wall, 1), "summary": s,
            "log_tail": (proc.stdout + proc.stderr)[-2000:] if not s else ""}


def not_ok(s: dict) -> int:
    """Commands whose status was not 0 ok (fallbacks, uncertified steps), from status_counts."""
    return sum(n for key, n in (s.get("status_counts") or {}).items() if not key.startswith("0 "))


def row(i: int, r: dict) -> str:
    s = r["summary"]
    if not s:
        return f"| {i} | exit {r['exit']} | no summary | | | | | | |"
    stalls = s.get("stalls") or []
    longest_stall = max((st["length_s"] for st in stalls), default=0.0)
    clearance = s.get("min_clearance_m")
    gap = "n/a" if s.get("longest_cmd_gap_ms") is None else f"{s['longest_cmd_gap_ms']:.1f}"

    def val(key):
        v = s.get(key)
        return "n/a" if v is None else v

    return (f"| {i} | {'**yes**' if s.get('collided') else 'no'} | "
            f"{'n/a' if clearance is None else f'{clearance:.2f}'} | {val('deadline_misses')} | "
            f"{val('periods_without_cmd')} | {gap} | {len(stalls)} ({longest_stall:.2f} s) | "
            f"{not_ok(s)} | {val('cmd_timeouts')} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="quadrotor", choices=sorted(DURATION))
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--hogs", type=int, default=2, help="busy-loop processes beside the demo (default 2)")
    ap.add_argument("--duration", type=float, default=None, help="episode length [s] (default: make demo's)")
    ap.add_argument("--params", default=None, help="safety_filter parameters file (default: the scenario's)")
    ap.add_argument("--out", default=None, help="output folder (default out/under_load-<scenario>)")
    a = ap.parse_args(argv)
    out = Path(a.out or REPO / "out" / f"under_load-{a.scenario}")
    out.mkdir(parents=True, exist_ok=True)
    duration = a.duration or DURATION[a.scenario]
    hogs = start_hogs(a.hogs)
    results = []
    try:
        for i in range(a.runs):
            r = run_once(a.scenario, duration, out / f"run{i:02d}", a.params, 90 + (os.getpid() + i) % 100)
            results.append(r)
            print(f"run {i}: exit {r['exit']}, {r['wall_s']} s wall, collided={r['summary'].get('collided')}",
                  flush=True)
    finally:
        stop(hogs)
    header = (f"{a.scenario}, {a.runs} runs of {duration:g} s beside {a.hogs} busy loop(s), {cpu_name()}, "
              f"{os.cpu_count()} CPUs, {time.strftime('%Y-%m-%d')}")
    lines = [header, "",
             "| Run | Collided | Min clearance [m] | Deadline misses | Periods without a command | "
             "Longest gap [ms] | Stalls (longest) | Commands not ok | Simulator command timeouts |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines += [row(i, r) for i, r in enumerate(results)]
    collided = sum(bool(r["summary"].get("collided")) for r in results)
    failed = sum(not r["summary"] for r in results)
    stalls = sum(len(r["summary"].get("stalls") or []) for r in results)
    misses = sum(int(r["summary"].get("deadline_misses") or 0) for r in results)
    lines += ["", f"collisions {collided}/{a.runs}, runs without a summary {failed}, stalls {stalls}, "
                  f"deadline misses {misses}"]
    text = "\n".join(lines)
    print(text)
    (out / "under_load.json").write_text(json.dumps({"header": header, "runs": results}, indent=1))
    (out / "under_load.md").write_text(text + "\n")
    return 1 if collided or failed else 0


if __name__ == "__main__":
    sys.exit(main())
