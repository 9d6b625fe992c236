#!/usr/bin/env python3
"""Entry point: `plcbf_launch` (installed as a console script; see setup.py). Runs plcbf_ros.launch.cli.main()."""
import sys

from plcbf_ros.launch.cli import main

if __name__ == "__main__":
    sys.exit(main())
