"""pytest: the tests' own helpers (tests/interrupts.py) import from any folder
of the suite, which mirrors the package's subpackages; the suite simulates in
its own process, so it limits BLAS as the commands do.

The suite renders with RenderEngineVtk, as CI (no display) does, wherever it
runs: `camera.renderer: auto` would pick RenderEngineGl on a desktop, and a
GL engine in the process of the tests' VTK engines can fail on an X server.
The GL tests start their own Xvfb, in processes of their own."""

import os
import sys
from pathlib import Path

from handover.cli import limit_blas_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
limit_blas_threads()
os.environ.pop("DISPLAY", None)
