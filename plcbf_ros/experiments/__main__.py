"""`python -m plcbf_ros.experiments`: plcbf-eval."""
import sys

from .cli import main

sys.exit(main())
