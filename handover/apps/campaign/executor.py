"""How a campaign runs its episodes: a local process pool or Ray tasks.

The local pool uses the 'spawn' context (Drake's threads and a fork do not
mix) with processes that do not import the caller's main script, so a script
needs no `if __name__ == "__main__":` guard. A worker process runs
`EPISODES_PER_WORKER` episodes, then a fresh one takes over. A worker that
dies (a segfault) breaks the pool: the episodes then in flight are re-run one
by one, alone, and the one whose process dies again is recorded as crashed.
Once a `cli.StopRequest` is requested (Ctrl-C), no new episode starts and
those in flight finish; a second Ctrl-C abandons them.

Both backends run `worker.run_episode` and hand each result to `on_result`
in the parent, as it comes.
"""

import concurrent.futures as cf
import contextlib
import logging
import multiprocessing.context
import os
import sys
import types

from handover.apps.campaign.worker import (NATIVE_CRASH_FILE, WORKER_THREAD_ENV,
                                           crashed_result, run_episode, worker_init)

logger = logging.getLogger(__name__)

# Episodes a worker process runs before a fresh one replaces it. Each
# episode's Diagram stays alive in its process (pydrake keeps a Diagram with
# Python LeafSystems from being collected, ~25 MB an episode), and whatever
# else a long-lived process accumulates goes with it.
EPISODES_PER_WORKER = 12


@contextlib.contextmanager
def _main_module_hidden():
    """While a worker process starts: a stand-in `__main__` with no file and no
    spec, so 'spawn' tells the child to import no main module.

    'spawn' runs the parent's main script again in every child (as
    `__mp_main__`, spawn.get_preparation_data), so a script that calls
    `run_campaign` without an `if __name__ == "__main__":` guard would start
    a campaign again in each worker. The workers need none of it: the
    initializer and the episode function are `worker`'s."""
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is None:
            del sys.modules["__main__"]
        else:
            sys.modules["__main__"] = main


@contextlib.contextmanager
def _worker_environment():
    """While a worker process starts: `WORKER_THREAD_ENV` in os.environ, for
    the variables the user did not set; os.environ is restored after."""
    added = [var for var in WORKER_THREAD_ENV if var not in os.environ]
    os.environ.update({var: WORKER_THREAD_ENV[var] for var in added})
    try:
        yield
    finally:
        for var in added:
            os.environ.pop(var, None)


class _SpawnProcessWithoutMain(multiprocessing.context.SpawnProcess):
    """A 'spawn' process whose child does not import the parent's main script
    and starts with `WORKER_THREAD_ENV`."""

    def start(self):
        with _main_module_hidden(), _worker_environment():
            super().start()


class _SpawnContextWithoutMain(multiprocessing.context.SpawnContext):
    """The 'spawn' context of the campaign's pool (processes: `_SpawnProcessWithoutMain`).
    'spawn', not 'fork': Drake's threads and a fork do not mix."""

    Process = _SpawnProcessWithoutMain


SPAWN_CONTEXT = _SpawnContextWithoutMain()


def _terminate_workers(pool: cf.ProcessPoolExecutor) -> None:
    """Kills a pool's worker processes at once (their episodes are abandoned)."""
    if hasattr(pool, "terminate_workers"):  # Python >= 3.14
        pool.terminate_workers()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            process.terminate()


def _pool_pass(tasks: list[dict], workers: int, on_result, stop=None) -> tuple[list, list]:
    """Runs tasks in one process pool until done, until the pool breaks, until
    it has started `workers * EPISODES_PER_WORKER` of them (so its processes
    are replaced) or until `stop.requested` (then the episodes in flight
    finish, no new one starts). A KeyboardInterrupt (a second Ctrl-C) kills
    the workers and propagates: the episodes in flight are abandoned,
    unrecorded.

    Returns (suspects, unsubmitted): the tasks in flight when a worker died,
    and those not started yet.
    """
    queue = list(tasks)
    inflight = {}
    suspects = []
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=SPAWN_CONTEXT,
                                  initializer=worker_init)
    stopping = lambda: stop is not None and stop.requested  # noqa: E731
    budget = workers * EPISODES_PER_WORKER
    try:
        while queue or inflight:
            broken = False
            while (queue and len(inflight) < workers and not suspects and not stopping()
                   and budget > 0):
                task = queue.pop(0)
                try:
                    future = pool.submit(run_episode, task)
                except cf.process.BrokenProcessPool:
                    # A worker died since the last wait (a race on a fast
                    # machine): this task never started.
                    queue.insert(0, task)
                    broken = True
                    break
                inflight[future] = task
                budget -= 1
            if not inflight:
                break
            if not broken:
                # A timeout, so that a Ctrl-C stops scheduling within a second.
                done, _ = cf.wait(inflight, timeout=0.5, return_when=cf.FIRST_COMPLETED)
                for future in done:
                    task = inflight.pop(future)
                    try:
                        on_result(future.result())
                    except cf.process.BrokenProcessPool:
                        suspects.append(task)
            if suspects or broken:  # the pool is broken: collect the rest of the flight
                for future, task in inflight.items():
                    try:
                        on_result(future.result())
                    except cf.process.BrokenProcessPool:
                        suspects.append(task)
                inflight.clear()
                break
    except KeyboardInterrupt:
        _terminate_workers(pool)
        raise
    finally:  # on an interrupt too: what has not started is not started
        pool.shutdown(wait=True, cancel_futures=True)
    return suspects, queue


def run_local(tasks: list[dict], workers: int, on_result, stop=None) -> None:
    """Runs the tasks in a local 'spawn' process pool of `workers` processes.

    A worker that dies takes the pool down; the episodes then in flight are
    re-run alone, each in a fresh one-process pool, and the one that dies
    again is recorded as crashed; the others go on in a fresh pool. A pool
    runs at most `EPISODES_PER_WORKER` episodes a worker, then a fresh pool
    takes the rest. Once `stop.requested`, no new episode starts (`_pool_pass`).
    """
    queue = list(tasks)
    while queue and not (stop is not None and stop.requested):
        suspects, queue = _pool_pass(queue, workers, on_result, stop)
        if suspects:
            logger.warning("a worker process died with %s in flight; each is re-run alone "
                           "(a Python stack, if the process died of a signal, is in its "
                           "folder's %s)", ", ".join(
                               f"{t['family']}/{t['variant']} seed {t['seed']}"
                               for t in suspects), NATIVE_CRASH_FILE)
        for task in suspects:
            if stop is not None and stop.requested:
                break
            again, _ = _pool_pass([task], 1, on_result)
            for t in again:
                logger.error("episode %s/%s seed %d: its worker process died",
                             t["family"], t["variant"], t["seed"])
                on_result(crashed_result(t, "the worker process died (a crash in native "
                                            "code or os._exit; rerun it alone to see why)"))


def import_ray():
    """Ray, or an error that says how to get it (it is an optional extra)."""
    try:
        import ray
    except ImportError as e:
        raise RuntimeError("--backend ray needs Ray, an optional dependency: "
                           "pip install 'ray>=2.9' (or the project's [ray] extra)") from e
    return ray


def run_ray(tasks: list[dict], workers: int, on_result, address: str | None = None,
            stop=None) -> None:
    """Runs the tasks as Ray tasks (`ray.init(address=address)`; None starts a
    local instance with `workers` CPUs). On a cluster, every node needs this
    package installed and `--out` on a file system all nodes share. Once
    `stop.requested`, the tasks not yet finished are cancelled (Ray queued
    them all at once, so there is no "in flight" to wait for)."""
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        kwargs = dict(address=address, include_dashboard=False, log_to_driver=False,
                      runtime_env={"env_vars": dict(WORKER_THREAD_ENV)})
        if address is None:
            kwargs["num_cpus"] = workers
        ray.init(**kwargs)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_episode)
        refs = {remote.remote(task): task for task in tasks}
        while refs:
            if stop is not None and stop.requested:
                for ref in refs:
                    ray.cancel(ref, force=True)
                break
            done, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
            for ref in done:
                task = refs.pop(ref)
                try:
                    on_result(ray.get(ref))
                except ray.exceptions.RayError as e:
                    on_result(crashed_result(task, f"{type(e).__name__}: {e}"))
    finally:
        if started:
            ray.shutdown()


def _ray_episode(task: dict) -> dict:
    worker_init()
    return run_episode(task)
