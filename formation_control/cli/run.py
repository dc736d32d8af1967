"""formation-run: a whole formation from one scenario file (formation_control.orchestration)."""

import sys

from formation_control.orchestration.orchestrator import main

__all__ = ['main']

if __name__ == '__main__':
    sys.exit(main())
