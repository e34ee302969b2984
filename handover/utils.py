"""Small helpers shared by every module: where the models live, the parser."""

from pathlib import Path

import numpy as np

from pydrake.multibody.parsing import Parser

PACKAGE_NAME = "handover"


def models_dir() -> Path:
    """The folder holding `package.xml` and every model file of the project."""
    # The one place that knows the repository layout (models/ beside handover/).
    path = Path(__file__).resolve().parent.parent / "models"
    if not (path / "package.xml").is_file():
        raise FileNotFoundError(
            f"models folder not found at {path}: install the package in editable "
            "mode from a checkout (`pip install -e .`, as `make` does)")
    return path


def ConfigureParser(parser: Parser) -> Parser:
    """Registers the `handover` package so `package://handover/...` resolves."""
    package_map = parser.package_map()
    if not package_map.Contains(PACKAGE_NAME):
        package_map.Add(PACKAGE_NAME, str(models_dir()))
    return parser


def resolve_package_url(url: str) -> Path:
    """The file a `package://handover/...` URL (or a plain path) names.

    Raises:
        FileNotFoundError: the file does not exist; the message names the URL.
    """
    prefix = f"package://{PACKAGE_NAME}/"
    path = models_dir() / url[len(prefix):] if url.startswith(prefix) else Path(url)
    if not path.is_file():
        raise FileNotFoundError(f"model file {url!r} not found (looked at {path})")
    return path


def step_toward(p: np.ndarray, goal: np.ndarray, max_step: float) -> np.ndarray:
    """p moved straight toward goal by at most max_step (Euclidean norm)."""
    p, goal = np.asarray(p, dtype=float), np.asarray(goal, dtype=float)
    d = goal - p
    dist = float(np.linalg.norm(d))
    return goal.copy() if dist <= max_step else p + d * (max_step / dist)
