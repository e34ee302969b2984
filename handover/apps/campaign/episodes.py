"""The episodes of a campaign and their folders: the plan (seeds × families ×
variants), each episode's scenario file and result, which are done (resume),
the code that ran them, and a table row per episode.

An episode's folder is DIR/<family>/<variant>/episode_<seed>/: scenario.yaml
(every field of the scenario it runs), result.json (how the run ended, written
last, whole or absent) and what `handover.apps.run.run` writes.
"""

import dataclasses
import json
import logging
import shlex
import subprocess
from pathlib import Path

import handover
from handover import __version__
from handover.config import require
from handover.sim.scenarios import LoadScenario, Scenario
from handover.utils import atomic_write_text
from handover.apps.campaign.randomize import (ABLATIONS, BASELINE, CampaignConfig,
                                              episode_parameters, episode_scenario)

logger = logging.getLogger(__name__)

RESULT_FILE = "result.json"
SCENARIO_FILE = "scenario.yaml"


def write_json(path: Path, data) -> None:
    """`data` as indented JSON, whole or absent (a temporary file, then renamed)."""
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")


def dump_scenario(scenario: Scenario, name: str) -> str:
    """The scenario as YAML, every field written (Drake's yaml_dump_typed), under
    the key `name`, so `LoadScenario(data=..., scenario_name=name)` reads it back."""
    from pydrake.common.yaml import yaml_dump_typed
    header = ("# Written by `handover campaign`: every field of the episode's scenario.\n"
              f"# Replay: handover run --scenario_file <this file> --scenario_name {name}\n")
    return header + yaml_dump_typed(scenario, schema=Scenario, child_name=name)


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode of a campaign (what the parent knows before running it)."""

    family: str
    variant: str
    seed: int
    out_dir: Path
    scenario_name: str
    scenario_yaml: str
    params: dict

    @property
    def arm(self) -> str:
        return f"{self.family}/{self.variant}"

    def task(self, meshcat: bool, inject: str | None) -> dict:
        """What the worker needs (plain data: picklable, Ray-serializable)."""
        return {"family": self.family, "variant": self.variant, "seed": self.seed,
                "out_dir": str(self.out_dir), "scenario_name": self.scenario_name,
                "scenario_yaml": self.scenario_yaml, "meshcat": meshcat, "inject": inject}

    @property
    def result_file(self) -> Path:
        return self.out_dir / RESULT_FILE

    def prepare(self) -> None:
        """Readies the folder for a run: the scenario file written, and no
        result, so that a result there is this run's."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.result_file.unlink(missing_ok=True)
        (self.out_dir / SCENARIO_FILE).write_text(self.scenario_yaml)

    def write_result(self, result: dict) -> None:
        write_json(self.result_file, result)

    def load_result(self) -> dict | None:
        """The recorded result, or None if the episode has none."""
        return json.loads(self.result_file.read_text()) if self.result_file.is_file() else None


def replay_command(scenario_file: Path, scenario_name: str, seed: int,
                   out: Path | None = None) -> str:
    """The `handover run` command line that replays an episode."""
    cmd = ["handover", "run", "--scenario_file", str(scenario_file),
           "--scenario_name", scenario_name, "--seed", str(seed)]
    if out is not None:
        cmd += ["--out", str(out)]
    return shlex.join(cmd)


def code_version() -> str:
    """The code that runs here: the package version, and when the package is a
    git checkout its commit (+".dirty" with uncommitted changes to tracked
    files), e.g. "0.1.0+gee664ac1f2b3.dirty". Computed once per process."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        root = Path(handover.__file__).resolve().parents[1]  # the checkout, if one
        version = __version__
        try:
            def git(*args):
                return subprocess.run(["git", "-C", str(root), *args], capture_output=True,
                                      text=True, timeout=10, check=True).stdout.strip()
            if Path(git("rev-parse", "--show-toplevel")).resolve() == root:
                version += "+g" + git("rev-parse", "--short=12", "HEAD")
                if git("status", "--porcelain", "--untracked-files=no"):
                    version += ".dirty"
        except (OSError, subprocess.SubprocessError):
            pass  # an installed package, or no git: the version alone
        _CODE_VERSION = version
    return _CODE_VERSION


_CODE_VERSION = None


def plan_episodes(base: Scenario, config: CampaignConfig, out_dir: Path, seeds,
                  families=("default",), ablations=(), inject: dict | None = None
                  ) -> list[Episode]:
    """Every episode of a campaign: seeds × families × (baseline + ablations)."""
    for name in ablations:
        require(name in ABLATIONS, "ablation", name, f"one of {sorted(ABLATIONS)}")
    inject = inject or {}
    variants = [BASELINE] + [ABLATIONS[a][0] for a in ablations]
    episodes = []
    for family in families:
        for variant in variants:
            for seed in seeds:
                scenario = episode_scenario(base, config, seed, family=family,
                                            variant=variant)
                params = episode_parameters(scenario)
                name = f"episode_{seed:04d}"
                if inject.get(seed) == "raise":
                    scenario = dataclasses.replace(scenario, duration=-1.0)
                episodes.append(Episode(
                    family=family, variant=variant, seed=int(seed),
                    out_dir=Path(out_dir) / family / variant / name, scenario_name=name,
                    scenario_yaml=dump_scenario(scenario, name), params=params))
    return episodes


def pending(plan: list[Episode], out_dir: Path, retry_failed: bool = False
            ) -> list[Episode]:
    """The episodes of `plan` to run: all but those done, an episode being done
    when its folder holds a result and the scenario it would run again (ok
    with metrics.json, or failed unless `retry_failed`). Logs a warning for
    the episodes that will run again because their scenario changed, and one
    for those kept that other code ran."""
    todo, kept = [], []
    for ep in plan:
        (kept if _is_done(ep, retry_failed) else todo).append(ep)
    logger.info("campaign %s: %d episodes, %d to run, %d already done", out_dir, len(plan),
                len(todo), len(plan) - len(todo))
    changed = [ep.seed for ep in todo if _scenario_changed(ep)]
    if changed:
        logger.warning("%d episodes in %s ran another scenario (the base, the ranges or "
                       "the code's defaults changed); running them again: seeds %s",
                       len(changed), out_dir, _seed_ranges(changed))
    _warn_other_code(kept)
    return todo


def _is_done(ep: Episode, retry_failed: bool) -> bool:
    if not (ep.result_file.is_file() and (ep.out_dir / SCENARIO_FILE).is_file()):
        return False
    if _scenario_changed(ep):
        return False
    try:
        result = ep.load_result()
    except json.JSONDecodeError:
        return False
    if result.get("status") == "ok":
        return (ep.out_dir / "metrics.json").is_file()
    return not retry_failed


def _scenario_changed(ep: Episode) -> bool:
    """Whether the episode's folder holds a scenario other than the one it would
    run: compared as loaded `Scenario` values, so a field this code added
    (written now, absent from an older file, which loads its default) or a
    change of layout alone does not count; what the code does is
    `code_version`'s to say."""
    scenario_file = ep.out_dir / SCENARIO_FILE
    if not scenario_file.is_file():
        return False
    saved = scenario_file.read_text()
    if saved == ep.scenario_yaml:
        return False
    try:
        return (LoadScenario(data=saved, scenario_name=ep.scenario_name)
                != LoadScenario(data=ep.scenario_yaml, scenario_name=ep.scenario_name))
    except Exception:  # unreadable, or the scenario it would run is invalid: changed
        return True


def _warn_other_code(kept: list[Episode]) -> None:
    """One warning for the kept episodes that other code ran. They are kept:
    most commits do not change what an episode does; a new --out runs all."""
    other = {}
    for ep in kept:
        ran_with = ep.load_result().get("code_version")
        if ran_with != code_version():
            other.setdefault(ran_with or "unknown", []).append(ep.seed)
    for version, seeds in other.items():
        logger.warning("%d episodes kept from code %s (this is %s), seeds %s; a new --out "
                       "folder runs them with this code", len(seeds), version,
                       code_version(), _seed_ranges(seeds))


def _seed_ranges(seeds) -> str:
    """[0, 1, 2, 5] -> "0-2, 5"."""
    seeds, parts = sorted(set(seeds)), []
    for s in seeds:
        if parts and s == parts[-1][1] + 1:
            parts[-1][1] = s
        else:
            parts.append([s, s])
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in parts)


def _flatten(prefix: str, value, out: dict) -> None:
    """A metric as table columns: lists by index, dicts by key (`a_b_0`)."""
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _flatten(f"{prefix}_{i}", v, out)
    elif isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}_{k}", v, out)
    else:
        out[prefix] = value


def table_rows(episodes: list[Episode]) -> list[dict]:
    """A row per episode: identity, parameters, every metric, status, error, replay."""
    rows = []
    for ep in episodes:
        row = {"family": ep.family, "variant": ep.variant, "seed": ep.seed}
        row.update(ep.params)
        result = ep.load_result() or {"status": "not_run", "error": ""}
        row["status"] = result.get("status")
        row["error"] = result.get("error", "")
        for key in ("final_phase", "final_planar_distance_m", "wall_s", "cpu_s", "pid",
                    "code_version"):
            row[key] = result.get(key)
        metrics_file = ep.out_dir / "metrics.json"
        if result.get("status") == "ok" and metrics_file.is_file():
            for key, value in json.loads(metrics_file.read_text()).items():
                _flatten(key, value, row)
        row["out_dir"] = str(ep.out_dir)
        row["replay"] = replay_command(ep.out_dir / SCENARIO_FILE, ep.scenario_name, ep.seed,
                                       ep.out_dir / "replay")
        rows.append(row)
    return rows

