"""`python -m plcbf_ros.replay.golden --out test/data`: record the golden bags the replay tests use.

Runs ``plcbf-launch <scenario>`` for a few simulated seconds of each scenario (each on its own DDS
domain), copies its run.mcap to OUT/<scenario>.mcap, and checks that it replays offline through the
core filter command for command (``plcbf-replay --check``; a recording that does not is made again,
see record). Re-record after a change that is meant
to change the filter's commands, and say so in the commit; the files stay well under 2 MB in all.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: scenario -> (simulated seconds, rate factor); long enough for the filter to intervene
GOLDEN = {"double_integrator": (10.0, 2.0), "highway": (8.0, 1.0), "quadrotor": (10.0, 1.0)}


def record(scenario: str, out: Path, domain_id: int, timeout: float = 300.0, attempts: int = 3):
    """One golden bag: plcbf-launch into a temporary folder, then OUT/<scenario>.mcap; (path, report).

    The recorder and the node receive their inputs independently: on a loaded machine the node can
    answer a nominal with another state/obstacles/friction than the recorder held, and that command
    cannot be replayed. A recording whose replay does not pass is made again (up to ``attempts``)."""
    from .offline import compare

    for attempt in range(attempts):
        bag = _launch(scenario, out, domain_id, timeout)
        report = compare(bag)
        if report.passed:
            break
        print(f"{scenario}: attempt {attempt + 1} does not replay identically (input race); "
              f"{report.summary(limit=2)}", file=sys.stderr)
    return bag, report


def _launch(scenario: str, out: Path, domain_id: int, timeout: float) -> Path:
    duration, rate = GOLDEN[scenario]
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    with tempfile.TemporaryDirectory(prefix=f"golden-{scenario}-") as tmp:
        run_dir = Path(tmp) / "run"
        proc = subprocess.run([sys.executable, "-m", "plcbf_ros.launch.cli", scenario, "--duration", str(duration),
                               "--rate-factor", str(rate), "--out", str(run_dir)],
                              env=env, capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0:
            raise RuntimeError(f"plcbf-launch {scenario} failed (exit {proc.returncode}): {proc.stdout[-1500:]}")
        out.mkdir(parents=True, exist_ok=True)
        dest = out / f"{scenario}.mcap"
        shutil.copyfile(run_dir / "run.mcap", dest)
    return dest


def main(argv=None) -> int:
    from ..precision import configure_cpu_runtime, enable_x64

    ap = argparse.ArgumentParser(prog="plcbf-golden", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("test/data"), help="folder of the bags (default test/data)")
    ap.add_argument("--scenario", action="append", choices=sorted(GOLDEN),
                    help="record only this scenario (repeatable; default all)")
    ap.add_argument("--domain-id", type=int, default=1 + (os.getpid() + 57) % 200)
    args = ap.parse_args(argv)
    configure_cpu_runtime()
    enable_x64()
    failed = 0
    for scenario in args.scenario or sorted(GOLDEN):
        try:
            bag, report = record(scenario, args.out, args.domain_id)
        except (RuntimeError, subprocess.TimeoutExpired) as exc:
            print(f"{scenario}: {exc}", file=sys.stderr)
            failed += 1
            continue
        print(f"{bag} ({bag.stat().st_size / 1024:.0f} KiB): {report.summary(limit=3)}")
        failed += not report.passed
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
