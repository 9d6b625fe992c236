#!/usr/bin/env python3
"""Entry point: `safety_filter` (installed as a console script; see setup.py). Runs plcbf_ros.nodes.safety_filter.main()."""
import sys

from plcbf_ros.nodes.safety_filter import main

if __name__ == "__main__":
    sys.exit(main())
