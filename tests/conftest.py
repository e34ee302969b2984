"""pytest: the tests' own helpers (tests/interrupts.py) import from any folder
of the suite, which mirrors the package's subpackages."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
