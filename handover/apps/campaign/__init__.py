"""`handover campaign`: many randomized handovers in parallel, and their statistics.

    handover campaign --scenario_file diagrams/paper.yaml [--scenario_name paper]
                      --episodes 100 [--workers N] [--backend local|ray] [--address A]
                      [--family NAME ...] [--ablation prediction|ergonomics|perception ...]
                      [--out DIR]

For each seed s (`--first_seed` … + `--episodes` − 1) and each arm (a family,
and the variant of an ablation), the episode's scenario is a pure function of
(base scenario, `CampaignConfig`, family, variant, s); it is written, field by
field, to DIR/<family>/<variant>/episode_<s>/scenario.yaml and run there with
`handover.apps.run.run` (no replay by default). Then DIR gets campaign.csv (a
row per episode: seed, the randomized parameters, every metric of
metrics.json, status, error, the replay command) and report.html.

- Parallel: a local 'spawn' process pool or Ray tasks (`--backend ray`, an
  optional dependency, imported only then), both running the same episode
  function.
- Resumable: an episode whose result.json exists and whose scenario.yaml loads
  as the scenario it would run again is skipped (failures too, unless
  `--retry_failed`). Each result records the code that ran it
  (`code_version`: the package version and git commit); an episode of other
  code is kept, with a warning, and the report says when its rows come from
  more than one version.
- Failures never stop the campaign: an exception is recorded with its message
  and traceback; a worker process that dies (a segfault) breaks the pool, the
  episodes that were in flight are re-run one by one, alone, and the one whose
  process dies again is recorded as crashed.

The modules, in the order an episode meets them:

- `randomize`: the ranges (`CampaignConfig`), the families and ablations,
  `episode_scenario`.
- `episodes`: the plan of episodes, their folders and results, what is done
  (resume), `code_version`, the table rows.
- `worker`: what runs in a worker process (`run_episode`).
- `executor`: the local pool and the Ray backend, Ctrl-C draining.
- `report`: campaign.csv and report.html (also `python -m
  handover.apps.campaign.report DIR`).
- `runner`: `run_campaign`, which ties them together.
- `cli`: the command line (`handover campaign`).

Test hook (documented, used by tests/apps/test_campaign.py): `--inject_failure S`
writes seed S's scenario with an invalid field (duration = -1), so loading it
in the worker raises the ConfigError the user would see; `--inject_failure S:exit`
makes the worker process exit abruptly (os._exit) before the run, as a crash
in native code would; `--inject_failure S:demand` fails a real DRAKE_DEMAND in
the worker (non-finite coefficients given to a MathematicalProgram
constraint), which pydrake raises as SystemExit.
"""
