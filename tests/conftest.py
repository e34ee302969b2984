"""pytest: the tests' own helpers (tests/interrupts.py) import from any folder
of the suite, which mirrors the package's subpackages; the suite simulates in
its own process, so it limits BLAS as the commands do."""

import sys
from pathlib import Path

from handover.cli import limit_blas_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
limit_blas_threads()
