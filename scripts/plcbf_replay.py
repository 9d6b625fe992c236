#!/usr/bin/env python3
"""Entry point: `plcbf-replay` (installed as a console script; see setup.py). Runs plcbf_ros.eval.replay.main()."""
import sys

from plcbf_ros.eval.replay import main

if __name__ == "__main__":
    sys.exit(main())
