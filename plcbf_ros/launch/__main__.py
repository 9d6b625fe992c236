"""`python -m plcbf_ros.launch SCENARIO`: plcbf-launch."""
import sys

from .cli import main

sys.exit(main())
