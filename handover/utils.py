"""Small helpers shared by every module: where the models live, the parser,
files written whole or not at all."""

import contextlib
import os
import resource
import uuid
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


def process_cpu_seconds(children: bool = True) -> float:
    """CPU seconds of this process, every thread, user + system; with
    `children`, also of its child processes that have finished."""
    whos = (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN) if children else (
        resource.RUSAGE_SELF,)
    return sum(u.ru_utime + u.ru_stime for u in map(resource.getrusage, whos))


def diagrams_dir() -> Path:
    """The folder of the scenario files and diagram scripts, beside models/."""
    path = models_dir().parent / "diagrams"
    if not path.is_dir():
        raise FileNotFoundError(f"diagrams folder not found at {path}: run from a checkout")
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


@contextlib.contextmanager
def atomic_writer(path: str | Path, mode: str = "w", **open_kwargs):
    """A file object whose contents appear at `path` only when the block ends
    without an exception: written to a temporary file beside it, flushed to
    disk, then renamed over `path` (atomic on POSIX). A process killed or
    interrupted mid-write leaves the old file, or none, never half a file."""
    path = Path(path)
    # A unique name opened exclusively ("x"): the file gets the umask's
    # permissions, as a plain open() would give it (mkstemp's are 0600).
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, mode.replace("w", "x"), **open_kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Writes `text` to `path` whole or not at all (`atomic_writer`)."""
    with atomic_writer(path, "w") as f:
        f.write(text)


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
