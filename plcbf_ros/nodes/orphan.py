"""The orphan watchdog of plcbf-launch's children (no ROS, no JAX: a child imports it first and fast)."""
from __future__ import annotations

import os
import sys
import threading
import time

LAUNCHER_PID_ENV = "PLCBF_LAUNCHER_PID"     # set by plcbf-launch for its children (launch/children.py)
ORPHAN_GRACE_S = 5.0


def exit_when_orphaned(launcher_pid: int | None = None, grace_s: float = ORPHAN_GRACE_S,
                       poll_s: float = 0.25):
    """A daemon thread that ends this process ``grace_s`` after the launcher that started it died.

    The launcher's children get SIGTERM when it dies (its parent-death signal) and normally stop
    cleanly; a node stuck in a callback or in its shutdown (seen once under load: one node still
    running 30 s after the launcher was SIGKILLed) would otherwise outlive it, publishing to a robot
    nobody supervises. Orphaned: this process's parent is no longer ``launcher_pid`` (default: the
    pid in $PLCBF_LAUNCHER_PID; no thread when neither is given). Returns the thread, or None."""
    if launcher_pid is None:
        try:
            launcher_pid = int(os.environ[LAUNCHER_PID_ENV])
        except (KeyError, ValueError):
            return None

    def watch():
        while os.getppid() == launcher_pid:
            time.sleep(poll_s)
        time.sleep(grace_s)                       # the clean stop on SIGTERM has had its chance
        print(f"[{os.path.basename(sys.argv[0] or 'node')}] the launcher (pid {launcher_pid}) died and "
              f"this process had not stopped {grace_s:g} s later: exiting", file=sys.stderr, flush=True)
        os._exit(143)

    t = threading.Thread(target=watch, name="exit_when_orphaned", daemon=True)
    t.start()
    return t
