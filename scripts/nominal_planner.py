#!/usr/bin/env python3
"""Entry point: `nominal_planner` (installed as a console script; see setup.py). Runs plcbf_ros.nodes.nominal_planner.main()."""
import sys

from plcbf_ros.nodes.nominal_planner import main

if __name__ == "__main__":
    sys.exit(main())
