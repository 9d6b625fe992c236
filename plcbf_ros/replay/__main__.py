"""`python -m plcbf_ros.replay`: plcbf-replay."""
import sys

from .cli import main

sys.exit(main())
