#!/usr/bin/env python3
"""Entry point: `simulator` (installed as a console script; see setup.py). Runs plcbf_ros.nodes.simulator.main()."""
import sys

from plcbf_ros.nodes.simulator import main

if __name__ == "__main__":
    sys.exit(main())
