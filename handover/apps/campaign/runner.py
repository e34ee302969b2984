"""A campaign's one invocation: plan its episodes, skip those done, run the
rest (`executor`), record each result as it comes, then write campaign.json,
campaign.csv and report.html (`report`). `handover campaign` (`cli`) is a
command line around `run_campaign`.
"""

import dataclasses
import logging
import os
import time
from pathlib import Path

from handover.config import require
from handover.sim.scenarios import LoadScenario, Scenario
from handover.apps.campaign import report
from handover.apps.campaign.episodes import (Episode, pending, plan_episodes, table_rows,
                                             write_json)
from handover.apps.campaign.executor import run_local, run_ray
from handover.apps.campaign.randomize import CampaignConfig

logger = logging.getLogger(__name__)


def run_campaign(*, base: Scenario, config: CampaignConfig, out_dir: str | Path,
                 episodes: int, first_seed: int = 0, families=("default",), ablations=(),
                 workers: int | None = None, backend: str = "local",
                 address: str | None = None, meshcat: bool = False,
                 retry_failed: bool = False, inject_failure: dict | None = None,
                 base_description: dict | None = None, stop=None) -> dict:
    """Runs (or resumes) a campaign into `out_dir`; writes campaign.csv,
    campaign.json and report.html. Returns the report's summary
    (`report.write_report`: per-arm statistics, targets, paired ablations,
    worst episodes).

    Args:
        base: the scenario every episode randomizes.
        config: the randomization.
        out_dir: the campaign folder.
        episodes: how many seeds, from `first_seed`.
        families: names in `randomize.FAMILIES`.
        ablations: names in `randomize.ABLATIONS`; each seed also runs each variant.
        workers: parallel episodes (default: the machine's CPU count).
        backend: "local" (process pool) or "ray".
        address: the Ray cluster (None: a local instance).
        meshcat: record replay.html in each episode folder.
        retry_failed: re-run the episodes recorded as failed.
        inject_failure: test hook, {seed: "raise" | "exit" | "demand"} (the
            package's docstring, `handover.apps.campaign`).
        base_description: how the base was given (file, name), for the report.
        stop: a `cli.StopRequest`: once requested, no new episode starts, the
            ones in flight finish, and the outputs cover what finished (a
            KeyboardInterrupt, its second Ctrl-C, abandons those in flight).
            The summary then says `interrupted`; running the campaign again
            into `out_dir` resumes it.
    """
    require(episodes >= 1, "episodes", episodes, "an integer >= 1")
    require(backend in ("local", "ray"), "backend", backend, "'local' or 'ray'")
    workers = workers or os.cpu_count() or 1
    require(workers >= 1, "workers", workers, "an integer >= 1")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    inject_failure = inject_failure or {}
    seeds = list(range(first_seed, first_seed + episodes))
    plan = plan_episodes(base, config, out_dir, seeds, families, ablations, inject_failure)
    todo = pending(plan, out_dir, retry_failed)
    by_key = {(ep.family, ep.variant, ep.seed): ep for ep in todo}
    tasks = []
    for ep in todo:
        ep.prepare()
        kind = inject_failure.get(ep.seed)
        tasks.append(ep.task(meshcat, kind if kind in ("exit", "demand") else None))
    count = {"done": 0}

    def on_result(result: dict):
        ep = by_key[(result["family"], result["variant"], result["seed"])]
        ep.write_result(result)
        count["done"] += 1
        elapsed = time.perf_counter() - wall0
        left = elapsed / count["done"] * (len(tasks) - count["done"])
        logger.info("[%d/%d] %s seed %d: %s %s (%.0f min left at this pace)", count["done"],
                    len(tasks), ep.arm, ep.seed, result["status"],
                    result.get("error", "")[:200], left / 60.0)

    wall0 = time.perf_counter()
    started = time.time()
    abandoned = False
    try:
        if tasks:
            if backend == "ray":
                run_ray(tasks, workers, on_result, address, stop)
            else:
                run_local(tasks, workers, on_result, stop)
    except KeyboardInterrupt:  # a second Ctrl-C: the episodes in flight are dropped
        abandoned = True
    wall = time.perf_counter() - wall0
    results = [r for r in (ep.load_result() for ep in todo) if r is not None]
    info = report.load_info(out_dir)
    info.setdefault("invocations", [])
    info.update(base=base_description or {}, config=dataclasses.asdict(config),
                families=list(families), ablations=list(ablations), seeds=seeds)
    interrupted = abandoned or (stop is not None and stop.requested)
    info["invocations"].append({
        "started": started, "wall_s": wall, "backend": backend, "workers": workers,
        "cpu_count": os.cpu_count(), "episodes_run": len(results),
        "episodes_planned": len(tasks), "interrupted": interrupted,
        "episode_wall_s": sum(r["wall_s"] or 0.0 for r in results),
        "episode_cpu_s": sum(r["cpu_s"] or 0.0 for r in results),
        "worker_pids": sorted({r["pid"] for r in results if r.get("pid") is not None}),
    })
    write_json(out_dir / report.INFO_FILE, info)
    summary = write_outputs(out_dir, plan, info)
    summary["interrupted"] = interrupted
    summary["episodes_done"] = len(plan) - len(tasks) + len(results)
    summary["episodes_planned"] = len(plan)
    return summary


def write_outputs(out_dir: Path, plan: list[Episode], info: dict) -> dict:
    """campaign.csv and report.html of the planned episodes (those not run yet
    are rows of status "not_run"); returns the report's summary."""
    rows = table_rows(plan)
    report.write_table(rows, out_dir / report.TABLE_FILE)
    return report.write_report(out_dir, rows=rows, info=info)


def rewrite_report(*, base: Scenario, config: CampaignConfig, out_dir: str | Path,
                   episodes: int, first_seed: int = 0, families=("default",), ablations=(),
                   inject_failure: dict | None = None, recompute: bool = False) -> dict:
    """campaign.csv and report.html of the campaign in `out_dir` written again
    from its episode folders and campaign.json, running nothing. The arguments
    name the episodes as `run_campaign`'s do. With `recompute`, each finished
    episode's metrics.json is first derived again from its log.npz
    (`run.recompute_metrics`): a metric added since the campaign ran is then
    in the report. Returns the report's summary."""
    from handover.apps.run import recompute_metrics

    out_dir = Path(out_dir)
    seeds = range(first_seed, first_seed + episodes)
    plan = plan_episodes(base, config, out_dir, seeds, families, ablations, inject_failure)
    if recompute:
        done = [ep for ep in plan if (ep.out_dir / "log.npz").is_file()
                and (ep.out_dir / "metrics.json").is_file()]
        for ep in done:
            recompute_metrics(ep.out_dir, LoadScenario(data=ep.scenario_yaml,
                                                       scenario_name=ep.scenario_name))
        logger.info("metrics derived again from the logs of %d episodes", len(done))
    return write_outputs(out_dir, plan, report.load_info(out_dir))
