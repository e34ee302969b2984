"""What runs in a campaign's worker process, the same for the local pool and
for Ray: `worker_init` once per process, then `run_episode` per episode, which
never raises for a failing episode but records it.
"""

import contextlib
import faulthandler
import logging
import os
import signal
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from handover.sim.scenarios import LoadScenario
from handover.apps.campaign.episodes import code_version

logger = logging.getLogger(__name__)

# The Python stacks of a worker that died of a fatal signal in this episode.
NATIVE_CRASH_FILE = "native_crash.txt"

# One thread per worker: the workers are the parallelism. LP_NUM_THREADS is
# Mesa llvmpipe's (the camera's renderer), which renders faster with one
# thread a worker than with more when the workers fill the cores.
# They are in the worker's environment from its start
# (executor._worker_environment): unpickling the initializer imports this
# module, so pydrake (its libgomp) and cv2 (its own OpenBLAS) are loaded, and
# have read them, before `worker_init` runs. A variable the user set is kept.
WORKER_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                     "MKL_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}


def worker_init():
    """A worker process's setup: SIGINT ignored, one thread, warnings logged."""
    # Ctrl-C in a terminal reaches every process of its group: the workers
    # leave it to the parent, which stops scheduling and decides what to keep.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for var, value in WORKER_THREAD_ENV.items():
        os.environ.setdefault(var, value)
    logging.basicConfig(level=logging.WARNING,
                        format="%(levelname)s %(name)s [episode worker]: %(message)s")


def _end_state(log_file: Path) -> dict:
    """How the run ended, from its log.npz: final phase and planar distance."""
    from handover.phases import Phase
    with np.load(log_file) as log:
        if len(log["t"]) == 0:
            return {}
        return {"final_phase": Phase.from_value(log["phase"][-1, 0]).name,
                "final_planar_distance_m": float(log["d_hr"][-1])}


def _fail_a_drake_demand():
    """The test hook "demand": non-finite coefficients given to a constraint
    fail a DRAKE_DEMAND, which pydrake raises as SystemExit."""
    from pydrake.solvers import MathematicalProgram
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(1)
    constraint = prog.AddLinearConstraint(np.eye(1), [0.0], [1.0], x)
    constraint.evaluator().UpdateCoefficients(np.full((1, 1), np.inf), [0.0], [1.0])


@contextlib.contextmanager
def native_traceback(out_dir: Path):
    """While an episode runs: if its process dies of a fatal signal (SIGSEGV,
    or SIGABRT from glibc's heap checks), faulthandler writes every thread's
    Python stack to out_dir/NATIVE_CRASH_FILE. Appended, so the trace of a
    worker that died survives the episode's re-run alone; the file is removed
    when it stayed empty."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / NATIVE_CRASH_FILE
    was_enabled = faulthandler.is_enabled()  # pytest's, in a test run in-process
    with open(path, "a") as f:
        faulthandler.enable(file=f, all_threads=True)
        try:
            yield path
        finally:
            faulthandler.disable()
            if was_enabled:
                faulthandler.enable(file=sys.__stderr__, all_threads=True)
    if path.stat().st_size == 0:
        path.unlink()


def run_episode(task: dict) -> dict:
    """Runs one episode (the function the pool and Ray both run). Never raises
    for a failing episode: the result says `status` "ok" or "failed" with the
    error and its traceback."""
    if task.get("inject") == "exit":
        os._exit(70)  # the test hook: a worker dying as a native crash would
    from handover.apps.run import run
    wall0, cpu0 = time.perf_counter(), time.process_time()
    result = {"family": task["family"], "variant": task["variant"], "seed": task["seed"],
              "pid": os.getpid(), "host": os.uname().nodename, "status": "ok",
              "error": "", "traceback": "", "code_version": code_version()}
    try:
        if task.get("inject") == "demand":
            _fail_a_drake_demand()
        scenario = LoadScenario(data=task["scenario_yaml"],
                                scenario_name=task["scenario_name"])
        out = Path(task["out_dir"])
        with native_traceback(out):
            run(scenario=scenario, out_dir=out, meshcat=task["meshcat"], progress=False)
        result.update(_end_state(out / "log.npz"))
    except (Exception, SystemExit) as e:  # every failure is recorded; the campaign goes on
        # SystemExit: pydrake raises it for a failed DRAKE_DEMAND. Uncaught,
        # the pool hands it to the parent, which exits (the whole campaign).
        result.update(status="failed", error=f"{type(e).__name__}: {e}",
                      traceback=traceback.format_exc())
        logger.warning("episode %s/%s seed %d failed: %s", task["family"], task["variant"],
                       task["seed"], result["error"])
    result.update(wall_s=time.perf_counter() - wall0, cpu_s=time.process_time() - cpu0,
                  finished=time.time())
    return result


def crashed_result(task: dict, why: str) -> dict:
    """The result of an episode whose worker process died."""
    return {"family": task["family"], "variant": task["variant"], "seed": task["seed"],
            "pid": None, "host": None, "status": "crashed", "error": why,
            "traceback": "", "wall_s": None, "cpu_s": None, "finished": time.time(),
            "code_version": code_version()}
