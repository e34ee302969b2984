"""A computation of the Diagram's process done in a worker process
(`ServiceWorker`): the NMPC's solves with `nmpc.solver_process: worker`.

The worker is a new Python process (`python -m handover.workers`, not a
fork: Drake's solvers and BLAS keep threads; not multiprocessing's spawn,
which re-imports the script that started the run). It builds its service
from a factory ("module:function") and the service's picklable setup, then
answers the requests it receives, in order, over a socket pair. A
request's reply depends only on the request, so the worker is only where
the work is done: when it fails (it died, or did not answer within
`RESULT_TIMEOUT_S`), the service is built in this process and answers
from then on, the log says so, and the run goes on with the same replies.
The worker ignores Ctrl-C (the run saves and stops it) and ends when its
pipe closes. Replies too large for the pipe go through `SharedSlots`.
"""

import collections
import importlib
import logging
import mmap
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import weakref
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

#: How long a reply may take before the worker is given up (s). The first
#: waits for the worker's start (~3 s); an IPOPT cold start may take ~30 s.
RESULT_TIMEOUT_S = 120.0
#: Replies kept for requests asked again (a cloned Context).
KEPT_RESULTS = 8


_IN_WORKER = False


def is_worker_process() -> bool:
    """Whether this process is a `ServiceWorker`'s worker."""
    return _IN_WORKER


def build_service(factory: str, setup):
    """The service `factory` ("module:function") makes of `setup`."""
    module, function = factory.split(":")
    return getattr(importlib.import_module(module), function)(setup)


def _spin(connection, seconds: float) -> None:
    """Waits up to `seconds` for a message without sleeping: a process that
    sleeps between messages a few ms apart wakes on a cold core (a 2 ms
    solve then takes 3 ms of CPU on this project's machines)."""
    if seconds > 0:
        end = time.perf_counter() + seconds
        while not connection.poll(0) and time.perf_counter() < end:
            pass


def _worker_main(connection):
    """The worker process: builds its service, then answers each request, in order."""
    global _IN_WORKER
    _IN_WORKER = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from handover.cli import limit_blas_threads
    limit_blas_threads()
    try:
        factory, setup, spin_s = connection.recv()
        service = build_service(factory, setup)
        connection.send(("ready", time.process_time()))
    except Exception as e:  # noqa: BLE001 (reported: the caller answers itself)
        connection.send(("failed", f"{type(e).__name__}: {e}", time.process_time()))
        return
    while True:
        try:
            _spin(connection, spin_s)
            request = connection.recv_bytes()
        except (EOFError, OSError):
            return
        if not request:  # the caller closes
            return
        try:
            connection.send(("result", service(request), time.process_time()))
        except OSError:  # the run ended (its pipe closed) while this was computed
            return


class ServiceWorker:
    """Answers requests with `service(request)` in a worker process (the
    module docstring), where `service = build_service(factory, setup)`.

    A request is bytes (which name it too: the same bytes, the same
    request). `submit` sends it at once, so the worker computes while the
    caller goes on; `result` takes its reply, waiting for it if need be.
    The service must be a pure function of its request (the replies are the
    same in this process when the worker is given up).

    Args:
        name: what the log calls the worker, e.g. "NMPC worker".
        factory: "module:function" building the service from `setup`.
        setup: picklable.
        spin_s: how long each side waits for the other's next message
            without sleeping [s] (`_spin`; CPU spent for speed: for requests
            a few ms apart, when a core is free for it).
    """

    def __init__(self, name: str, factory: str, setup, spin_s: float = 0.0):
        self.name = name
        self._factory, self._setup, self._spin_s = factory, setup, float(spin_s)
        self._process = None  # started at the first request: a Diagram never run costs none
        self._connection = None
        self._finalizer = None
        self._ready = False
        self._cpu = 0.0
        self._fallback = None  # the service in this process, once the worker is given up
        self._in_flight = collections.deque()  # the requests sent, oldest first
        self._results = collections.OrderedDict()
        self._calls = {}  # `call`'s replies, by its token in _in_flight
        self.wait_s = 0.0  # wall time spent waiting for replies
        self.waits = 0  # replies that were not there when asked for
        self.answered = 0  # replies from the worker

    @property
    def in_worker(self) -> bool:
        """False once the worker has been given up."""
        return self._fallback is None

    def start(self) -> None:
        """Starts the worker and waits until it is ready (else the first
        request starts it)."""
        if self._process is None and self._fallback is None:
            self._start()
        while not self._ready and self._fallback is None:
            self._receive()

    def ready(self) -> bool:
        """Whether the worker is ready for requests: starts it, without waiting."""
        if self._fallback is not None:
            return False
        if self._process is None:
            self._start()
        if not self._ready:
            self._drain()
        return self._ready and self._fallback is None

    def has(self, request: bytes) -> bool:
        """Whether the request was sent (or answered)."""
        return request in self._results or (self._fallback is None
                                             and request in self._in_flight)

    def submit(self, request: bytes) -> None:
        """Sends a request (not empty), which the worker starts on at once."""
        key = request
        if self._fallback is not None or key in self._results or key in self._in_flight:
            return
        if self._process is None:
            self._start()
        try:
            self._connection.send_bytes(key)
        except (OSError, ValueError) as e:
            self._give_up(f"the pipe to it failed ({e})")
            return
        self._in_flight.append(key)

    def result(self, request: bytes):
        """The reply to `request`: waits for the worker; submits it first
        if it was not."""
        key = request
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
        return self._fallback(request)

    def call(self, request: bytes):
        """The reply to `request`, asked now and not kept (for requests
        whose reply changes, e.g. a profile's totals): waits for it."""
        if self._fallback is None and self._process is None:
            self._start()
        if self._fallback is None:
            token = _Call()
            try:
                self._connection.send_bytes(request)
            except (OSError, ValueError) as e:
                self._give_up(f"the pipe to it failed ({e})")
            else:
                self._in_flight.append(token)
                while self._fallback is None and token not in self._calls:
                    self._receive()
                if token in self._calls:
                    return self._calls.pop(token)
        return self._fallback(request)

    @property
    def started(self) -> bool:
        """Whether the worker was started (or, failed, replaced)."""
        return self._process is not None or self._fallback is not None

    @property
    def pid(self) -> int | None:
        """The worker's process id (None before it starts)."""
        return self._process.pid if self._process is not None else None

    def cpu_seconds(self) -> float:
        """The worker's CPU time so far (s), as it last reported."""
        return self._cpu

    def close(self) -> None:
        """Stops the worker (waits up to 5 s, then kills it)."""
        if self._finalizer is not None:
            self._finalizer()

    # -- internals ------------------------------------------------------------
    def _start(self):
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        # The worker imports this very package, wherever it was imported from.
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join(
            [root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        self._process = subprocess.Popen(
            [sys.executable, "-m", "handover.workers", str(theirs.fileno())],
            pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, env=env,
            start_new_session=True)
        theirs.close()
        self._connection = Connection(ours.detach())
        # A run that ends without closing still stops the worker (a finalizer
        # also runs at exit).
        self._finalizer = weakref.finalize(self, _stop, self._connection, self._process)
        try:
            self._connection.send((self._factory, self._setup, self._spin_s))
        except OSError:
            pass  # the worker is gone: the first wait gives up on it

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
            _spin(self._connection, self._spin_s)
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
            self._ready = True
            logger.info("%s (pid %d) started", self.name, self._process.pid)
        elif kind == "failed":
            self._give_up(f"it could not start ({message[1]})")
        elif kind == "result":  # to the oldest request in flight: they are answered in order
            key = self._in_flight.popleft()
            if isinstance(key, _Call):
                self._calls[key] = message[1]
                return
            self._results[key] = message[1]
            self.answered += 1
            while len(self._results) > KEPT_RESULTS:
                self._results.popitem(last=False)

    def _give_up(self, why: str):
        """From now on, requests are answered in this process."""
        logger.error("%s: %s; computing in this process from now on (the same "
                     "results, slower)", self.name, why)
        self._in_flight.clear()
        if self._finalizer is not None:
            self._finalizer()
        self._fallback = build_service(self._factory, self._setup)


class SharedSlots:
    """Slots of float64 values in one memory-mapped file that a process and
    its worker both map: for replies too large to pickle through the pipe
    at every step (the RTI's prepared QP, ~1.3 MB: pickling, sending and
    reading it would cost each side ~0.3 ms). The worker writes a slot and
    replies with its index; the reader takes numpy views, no copy.

    Pickled, it attaches to the same file (the worker's copy); the creator
    removes the file when it is closed or collected.

    Args:
        slot_values: floats per slot.
        slots: how many.
    """

    def __init__(self, slot_values: int, slots: int = 2, path: str | None = None):
        self.slot_values, self.slots = int(slot_values), int(slots)
        size = 8 * self.slot_values * self.slots
        if path is None:
            shm = "/dev/shm"
            folder = shm if os.path.isdir(shm) and os.access(shm, os.W_OK) else None
            fd, path = tempfile.mkstemp(prefix="handover-slots-", dir=folder)
            os.ftruncate(fd, size)
            self._finalizer = weakref.finalize(self, _remove, path)
        else:
            fd = os.open(path, os.O_RDWR)
            self._finalizer = None
        try:
            self._map = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.path = path
        self.views = {}  # what its users make of the slots, kept with them
        self._array = np.frombuffer(self._map, dtype=float).reshape(self.slots,
                                                                   self.slot_values)

    def slot(self, index: int) -> np.ndarray:
        """Slot `index` (slot_values,), a writable view."""
        return self._array[index]

    def close(self) -> None:
        """Removes the file (the creator's; the maps stay valid until collected)."""
        if self._finalizer is not None:
            self._finalizer()

    def __reduce__(self):
        return SharedSlots, (self.slot_values, self.slots, self.path)


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


class _Call:
    """Marks a `ServiceWorker.call` among the requests in flight."""


def _stop(connection, process):
    """Asks the worker to end, then makes sure it has."""
    try:
        connection.send_bytes(b"")  # "close"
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
    # The package's module, not this `__main__` copy of it: the services
    # import `handover.workers` and must see `is_worker_process()`.
    from handover import workers
    workers._worker_main(Connection(int(sys.argv[1])))
