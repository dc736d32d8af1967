"""``python -m formation_control.bench.benchmark``: formation-bench."""

import sys

from formation_control.bench.benchmark import main

sys.exit(main())
