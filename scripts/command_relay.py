#!/usr/bin/env python3
"""Entry point: `command_relay` (installed as a console script; see setup.py). Runs plcbf_ros.nodes.relay.main()."""
import sys

from plcbf_ros.nodes.relay import main

if __name__ == "__main__":
    sys.exit(main())
