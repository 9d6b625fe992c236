"""plcbf-launch starts its children without fork() from Python (launch/children.py ``spawn``): a launcher
that has imported JAX (it has: the worlds' dynamics) must not get JAX's "os.fork() was called" warning,
and a child must still go when the launcher is SIGKILLed (its parent-death signal). Plain processes, no ROS.
"""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# A stand-in launcher: JAX imported and its threads started, warnings shown; it starts one child that
# sleeps, prints the child's pid, then waits to be killed.
LAUNCHER = """
import sys, time, warnings
warnings.simplefilter("always")
import jax.numpy as jnp
jnp.zeros(3).block_until_ready()
from plcbf_ros.launch.children import spawn
log = open(sys.argv[1], "w")
child = spawn(["-c", "import time; time.sleep(120)"], None, log)
print(child.pid, flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_children_start_without_fork_and_die_with_the_launcher(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    launcher = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(tmp_path / "child.log")], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    child = None
    try:
        child = int(launcher.stdout.readline() or 0)
        assert child > 0, launcher.communicate(timeout=30)
        deadline = time.monotonic() + 30.0                 # until the child runs the sleep (exec'd)
        while time.monotonic() < deadline:
            with open(f"/proc/{child}/cmdline", "rb") as fh:
                cmdline = fh.read()
            if b"time.sleep(120)" in cmdline and b"import ctypes" not in cmdline:
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the child never exec'd its own command")
        launcher.kill()
        _, err = launcher.communicate(timeout=30)
        assert "os.fork() was called" not in err and "fork" not in err.lower(), err
        deadline = time.monotonic() + 30.0                 # bounds a hang: SIGTERM ends the sleep at once
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), "the child outlived the SIGKILLed launcher"
    finally:
        if launcher.poll() is None:
            launcher.kill()
        if child and _alive(child):
            os.kill(child, signal.SIGKILL)
