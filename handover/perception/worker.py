"""`camera.pipeline: worker`: the perception pipeline's frames measured in a
worker process (`WorkerMeasurer`), while the Diagram's process steps the
controller and the plant.

The worker is a `workers.ServiceWorker` whose service (`perception_service`)
builds its own `FrameMeasurer` from the pipeline's picklable
`PerceptionSetup` and answers the frames' requests in order. A request's
result depends only on the request, so the worker is only where the work is
done: when it fails (it died, or did not answer in time), the frames are
measured in this process from then on, the log says so, and the run goes on
with the same results. The worker ignores Ctrl-C (the run saves and stops
it) and ends when its pipe closes.
"""

import logging
import os

import numpy as np

from handover import workers

logger = logging.getLogger(__name__)

#: "module:function" the worker calls at its start when this is set, for an
#: object whose `totals` and `calls` (dicts by part) it reports on a "parts"
#: request: how `handover bench loop` times the worker's render, detect and
#: estimate (`bench_loop.worker_part_timer`).
PROFILE_ENV = "HANDOVER_WORKER_PROFILE"
#: OpenCV's own setting of its thread count; the worker keeps it when set.
OPENCV_THREADS_ENV = "OPENCV_FOR_THREADS_NUM"
#: The service's requests: a kind, then its body.
MEASURE, IMAGE, ENGINE, PARTS = b"m", b"i", b"e", b"p"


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


def perception_service(setup):
    """The worker's service (`workers.ServiceWorker`): a `FrameMeasurer` of
    `setup` answering `MEASURE` + a frame's request bytes with (the
    measurement, its log records), `IMAGE` + a time's bytes with that
    frame's RGB image (or None), `ENGINE` with the render engine, `PARTS`
    with (CPU seconds, calls) by part when `PROFILE_ENV` is set (else None).
    In a worker process, OpenCV detects on one thread."""
    from handover.perception.pipeline import FrameMeasurer
    timer = None
    if workers.is_worker_process():
        limit_opencv_threads()
        if os.environ.get(PROFILE_ENV):
            import importlib
            module, function = os.environ[PROFILE_ENV].split(":")
            timer = getattr(importlib.import_module(module), function)()
    measurer = FrameMeasurer(setup)

    def serve(request: bytes):
        kind, body = request[:1], request[1:]
        if kind == MEASURE:
            return measurer.measure(np.frombuffer(body, dtype=float))
        if kind == IMAGE:
            return measurer.image(float(np.frombuffer(body, dtype=float)[0]))
        if kind == ENGINE:
            return measurer.engine
        if kind == PARTS:
            return (dict(timer.totals), dict(timer.calls)) if timer is not None else None
        raise ValueError(f"perception worker: unknown request kind {kind!r}")

    return serve


class WorkerMeasurer:
    """Measures the pipeline's frames in a worker process (module docstring).

    Args:
        setup: the pipeline's `PerceptionSetup`.
    """

    def __init__(self, setup):
        self._worker = workers.ServiceWorker(
            "perception worker", "handover.perception.worker:perception_service", setup)
        self._engine = None

    def start(self) -> None:
        """Starts the worker and waits until it is ready (else the first
        request starts it)."""
        self._worker.start()

    @property
    def engine(self) -> str:
        """The worker's render engine (starts it, and waits for it)."""
        if self._engine is None:
            self._engine = self._worker.call(ENGINE)
            logger.info("perception worker: rendering with %s", self._engine)
        return self._engine

    def submit(self, request: np.ndarray) -> None:
        """Sends a request to the worker, which starts on it at once."""
        self._worker.submit(MEASURE + np.asarray(request, dtype=float).tobytes())

    def result(self, request: np.ndarray) -> tuple[np.ndarray, list]:
        """The request's (measurement, log records): waits for the worker."""
        return self._worker.result(MEASURE + np.asarray(request, dtype=float).tobytes())

    def image(self, t: float) -> np.ndarray | None:
        """The RGB frame measured at time t, if the worker still keeps it."""
        if not self._worker.started:
            return None
        return self._worker.call(IMAGE + np.float64(t).tobytes())

    def cpu_seconds(self) -> float:
        """The worker's CPU time so far (s), as it last reported."""
        return self._worker.cpu_seconds()

    def parts(self) -> tuple[dict, dict] | None:
        """(CPU seconds, calls) by part of the worker's frames, when it was
        started with `PROFILE_ENV` set; else None."""
        if not (self._worker.started and self._worker.in_worker):
            return None
        return self._worker.call(PARTS)

    @property
    def wait_s(self) -> float:
        """Wall time spent waiting for results [s]."""
        return self._worker.wait_s

    @property
    def waits(self) -> int:
        """Results that were not there when read."""
        return self._worker.waits

    @property
    def pid(self) -> int | None:
        """The worker's process id (None before it starts)."""
        return self._worker.pid

    def close(self) -> None:
        """Stops the worker (waits up to 5 s, then terminates it)."""
        self._worker.close()
