#!/usr/bin/env python3
"""Entry point: `plcbf_eval` (installed as a console script; see setup.py). Runs plcbf_ros.experiments.cli.main()."""
import sys

from plcbf_ros.experiments.cli import main

if __name__ == "__main__":
    sys.exit(main())
