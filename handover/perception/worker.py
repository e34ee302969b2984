"""`camera.pipeline: worker`: the perception pipeline's frames measured in a
worker process (`WorkerMeasurer`), while the Diagram's process steps the
controller and the plant.

The worker is a new Python process (`python -m handover.perception.worker`,
not a fork: the render engines and BLAS keep threads; not multiprocessing's
spawn, which re-imports the script that started the run) that builds its
own `FrameMeasurer` from the pipeline's picklable `PerceptionSetup` and
answers requests in order over a socket pair. A
request's result depends only on the request, so the worker is only where
the work is done: when it fails (it died, or did not answer within
`RESULT_TIMEOUT_S`), the pipeline measures in this process from then on and
says so in the log, and the run goes on with the same results. The worker
ignores Ctrl-C (the run saves and stops it) and ends when its pipe closes.
"""

import collections
import logging
import os
import signal
import socket
import subprocess
import sys
import time
import weakref
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

#: How long a result may take before the worker is given up (s): a frame
#: takes ~10-50 ms; the first waits for the worker's start (~3 s).
RESULT_TIMEOUT_S = 60.0
#: Results kept for requests read again (a cloned Context, the monitor).
KEPT_RESULTS = 8
#: "module:function" the worker calls at its start when this is set, for an
#: object whose `totals` and `calls` (dicts by part) it reports on a "parts"
#: request: how `handover bench loop` times the worker's render, detect and
#: estimate (`bench_loop.worker_part_timer`).
PROFILE_ENV = "HANDOVER_WORKER_PROFILE"
#: OpenCV's own setting of its thread count; the worker keeps it when set.
OPENCV_THREADS_ENV = "OPENCV_FOR_THREADS_NUM"


def limit_opencv_threads() -> int:
    """Runs OpenCV's ArUco detection on the calling thread (unless
    $OPENCV_FOR_THREADS_NUM says otherwise); returns the thread count in use.

    The worker shares the machine's two cores with the Diagram's process:
    OpenCV's pool of threads only takes time from it, and costs more CPU
    than it saves (the worker's process 0.08 core-s per simulated second
    less on one thread, with VTK and with GL; the same detections, bit for
    bit).
    """
    import cv2
    if OPENCV_THREADS_ENV not in os.environ:
        cv2.setNumThreads(1)
    return cv2.getNumThreads()


def _worker_main(connection):
    """The worker process: its setup first, then measure each request
    received, in order."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from handover.cli import limit_blas_threads
    limit_blas_threads()
    limit_opencv_threads()
    from handover.perception.pipeline import FrameMeasurer
    timer = None
    try:
        if os.environ.get(PROFILE_ENV):
            import importlib
            module, function = os.environ[PROFILE_ENV].split(":")
            timer = getattr(importlib.import_module(module), function)()
        setup = connection.recv()
        measurer = FrameMeasurer(setup)
        connection.send(("ready", measurer.engine, time.process_time()))
    except Exception as e:  # noqa: BLE001 (reported to the pipeline, which measures itself)
        connection.send(("failed", f"{type(e).__name__}: {e}", time.process_time()))
        return
    while True:
        try:
            message = connection.recv()
        except (EOFError, OSError):
            return
        kind = message[0]
        if kind == "measure":
            _, key, request = message
            m, records = measurer.measure(request)
            reply = ("result", key, m, records, time.process_time())
        elif kind == "image":
            reply = ("image", message[1], measurer.image(message[1]), time.process_time())
        elif kind == "parts":
            parts = (dict(timer.totals), dict(timer.calls)) if timer is not None else None
            reply = ("parts", parts, time.process_time())
        else:  # "close"
            return
        try:
            connection.send(reply)
        except OSError:  # the run ended (its pipe closed) while this frame was measured
            return


class WorkerMeasurer:
    """Measures the pipeline's frames in a worker process (module docstring).

    Args:
        setup: the pipeline's `PerceptionSetup`.
    """

    def __init__(self, setup):
        self._setup = setup
        self._process = None  # started at the first request: a Diagram never run costs none
        self._connection = None
        self._finalizer = None
        self._engine = None
        self._cpu = 0.0
        self._fallback = None
        self._in_flight = collections.deque()  # keys sent, not yet answered
        self._results = collections.OrderedDict()
        self._images = {}
        self._parts = None  # the last "parts" reply
        self.wait_s = 0.0  # wall time spent waiting for results
        self.waits = 0  # results that were not there when read

    def _start(self):
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        # The worker imports this very package, wherever it was imported from.
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(
            [root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        self._process = subprocess.Popen(
            [sys.executable, "-m", "handover.perception.worker", str(theirs.fileno())],
            pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, env=env,
            start_new_session=True)
        theirs.close()
        self._connection = Connection(ours.detach())
        # A run that ends without closing the pipeline still stops the worker
        # (a finalizer also runs at exit).
        self._finalizer = weakref.finalize(self, _stop, self._connection, self._process)
        try:
            self._connection.send(self._setup)
        except OSError:
            pass  # the worker is gone: the first wait gives up on it

    # -- what the pipeline calls ----------------------------------------------
    def start(self) -> None:
        """Starts the worker and waits until it is ready (else the first
        request starts it)."""
        if self._process is None and self._fallback is None:
            self._start()
        self._wait_ready()

    @property
    def engine(self) -> str:
        """The worker's render engine (starts it, and waits for it)."""
        self.start()
        if self._fallback is not None:
            return self._fallback.engine
        return self._engine

    def submit(self, request: np.ndarray) -> None:
        """Sends a request to the worker, which starts on it at once."""
        if self._fallback is not None:
            return
        if self._process is None:
            self._start()
        key = request.tobytes()
        if key in self._results or key in self._in_flight:
            return
        try:
            self._connection.send(("measure", key, np.array(request)))
        except (OSError, ValueError) as e:
            self._give_up(f"the pipe to it failed ({e})")
            return
        self._in_flight.append(key)

    def result(self, request: np.ndarray) -> tuple[np.ndarray, list]:
        """The request's (measurement, log records): waits for the worker."""
        key = request.tobytes()
        if key in self._results:
            return self._results[key]
        if self._fallback is None and key not in self._in_flight:
            self.submit(request)
        self._drain()
        if self._fallback is None and key not in self._results:
            self.waits += 1
            start = time.perf_counter()
            while self._fallback is None and key not in self._results:
                self._receive()
            self.wait_s += time.perf_counter() - start
        if key in self._results:
            return self._results[key]
        return self._fallback.result(request)

    def image(self, t: float) -> np.ndarray | None:
        """The RGB frame measured at time t, if the worker still keeps it."""
        if self._fallback is not None:
            return self._fallback.image(t)
        if self._process is None:
            return None
        try:
            self._connection.send(("image", t))
        except (OSError, ValueError) as e:
            self._give_up(f"the pipe to it failed ({e})")
            return None
        while self._fallback is None and t not in self._images:
            self._receive()
        return self._images.pop(t, None)

    def cpu_seconds(self) -> float:
        """The worker's CPU time so far (s), as it last reported."""
        return self._cpu

    def parts(self) -> tuple[dict, dict] | None:
        """(CPU seconds, calls) by part of the worker's frames, when it was
        started with `PROFILE_ENV` set; else None."""
        if self._fallback is not None or self._process is None:
            return None
        self._parts = None
        try:
            self._connection.send(("parts",))
        except (OSError, ValueError) as e:
            self._give_up(f"the pipe to it failed ({e})")
            return None
        while self._fallback is None and self._parts is None:
            self._receive()
        return self._parts or None

    def close(self) -> None:
        """Stops the worker (waits up to 5 s, then terminates it)."""
        if self._finalizer is not None:
            self._finalizer()

    # -- internals ------------------------------------------------------------
    def _wait_ready(self):
        while self._engine is None and self._fallback is None:
            self._receive()

    def _drain(self):
        """Takes every message already there, without waiting."""
        try:
            while self._fallback is None and self._connection.poll(0):
                self._receive()
        except OSError:
            pass  # the next wait finds out

    def _receive(self):
        """One message from the worker, or the fallback when none comes."""
        deadline = time.monotonic() + RESULT_TIMEOUT_S
        try:
            while not self._connection.poll(1.0):
                if self._process.poll() is not None:
                    self._give_up(f"it ended (exit status {self._process.returncode})")
                    return
                if time.monotonic() > deadline:
                    self._give_up(f"no answer in {RESULT_TIMEOUT_S:.0f} s")
                    return
            message = self._connection.recv()
        except (EOFError, OSError) as e:
            self._give_up(f"it ended ({type(e).__name__})")
            return
        kind = message[0]
        self._cpu = message[-1]
        if kind == "ready":
            self._engine = message[1]
            logger.info("perception worker (pid %d) started, rendering with %s",
                        self._process.pid, self._engine)
        elif kind == "failed":
            self._give_up(f"it could not start ({message[1]})")
        elif kind == "result":
            _, key, m, records, _ = message
            if self._in_flight and self._in_flight[0] == key:
                self._in_flight.popleft()
            self._results[key] = (m, records)
            while len(self._results) > KEPT_RESULTS:
                self._results.popitem(last=False)
        elif kind == "image":
            self._images[message[1]] = message[2]
        elif kind == "parts":
            self._parts = message[1] or ()

    def _give_up(self, why: str):
        """From now on, frames are measured in this process."""
        from handover.perception.pipeline import InProcessMeasurer
        logger.error("perception worker: %s; measuring the frames in this process "
                     "from now on (the same results, slower)", why)
        self._in_flight.clear()
        if self._finalizer is not None:
            self._finalizer()
        self._fallback = InProcessMeasurer(self._setup)
        if self._engine is None:
            self._engine = self._fallback.engine


def _stop(connection, process):
    """Asks the worker to end, then makes sure it has."""
    try:
        connection.send(("close",))
    except (OSError, ValueError):
        pass
    try:
        connection.close()
    except OSError:
        pass
    try:
        process.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=1.0)


if __name__ == "__main__":
    _worker_main(Connection(int(sys.argv[1])))
