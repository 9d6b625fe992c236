#!/usr/bin/env python3
"""Entry point: `plcbf-replay` (installed as a console script; see setup.py). Runs plcbf_ros.replay.cli.main()."""
import sys

from plcbf_ros.replay.cli import main

if __name__ == "__main__":
    sys.exit(main())
