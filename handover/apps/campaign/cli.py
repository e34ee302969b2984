"""`handover campaign`: the command line of `runner.run_campaign`.

    handover campaign --scenario_file diagrams/paper.yaml [--scenario_name paper]
                      --episodes 100 [--workers N] [--backend local|ray] [--address A]
                      [--family NAME ...] [--ablation prediction|ergonomics|perception ...]
                      [--out DIR] [--report_only [--recompute_metrics]]

The flags of the scenario are `handover run`'s (`handover.cli.add_scenario_arguments`).
`--inject_failure` is the test hook of the package's docstring
(`handover.apps.campaign`).
"""

import argparse
import json
import logging
import sys

from handover import cli
from handover.config import ConfigError, InputError
from handover.apps.campaign.randomize import ABLATIONS, FAMILIES, LoadCampaignConfig
from handover.apps.campaign.report import INFO_FILE, REPORT_FILE, TABLE_FILE
from handover.apps.campaign.runner import rewrite_report, run_campaign


def _parse_inject(values) -> dict:
    inject = {}
    for v in values or []:
        seed, _, kind = v.partition(":")
        kind = kind or "raise"
        if not seed.isdigit() or kind not in ("raise", "exit", "demand"):
            raise ConfigError("--inject_failure", v,
                              "SEED or SEED:raise, SEED:exit, SEED:demand")
        inject[int(seed)] = kind
    return inject


def add_arguments(parser: argparse.ArgumentParser):
    cli.add_scenario_arguments(
        parser, seed=False,
        duration_help="simulated seconds per episode (default: the scenario's)")
    parser.add_argument("--campaign_file", default="diagrams/campaign.yaml",
                        help="YAML with the randomization ranges (default: %(default)s)")
    parser.add_argument("--campaign_name", default="campaign",
                        help="its key (default: %(default)s)")
    parser.add_argument("--episodes", type=cli.int_at_least(1), default=100,
                        help="seeds (default: 100)")
    parser.add_argument("--first_seed", type=cli.int_at_least(0), default=0,
                        help="the first seed")
    parser.add_argument("--workers", type=cli.int_at_least(1), default=None,
                        help="parallel episodes (default: the CPU count)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address (default: a local Ray instance)")
    parser.add_argument("--family", action="append", default=None, choices=list(FAMILIES),
                        help=f"episode family, repeatable: {', '.join(FAMILIES)} "
                             "(default: default)")
    parser.add_argument("--ablation", action="append", default=None, choices=sorted(ABLATIONS),
                        help="also run every seed with this variant, repeatable")
    parser.add_argument("--out", default=None,
                        help="campaign folder (default: out/campaign_<scenario_name>)")
    parser.add_argument("--meshcat", action="store_true",
                        help="record replay.html in every episode (large)")
    parser.add_argument("--retry_failed", action="store_true",
                        help="re-run episodes recorded as failed")
    parser.add_argument("--report_only", action="store_true",
                        help="only rewrite campaign.csv and report.html from DIR")
    parser.add_argument("--recompute_metrics", action="store_true",
                        help="with --report_only: first derive each episode's metrics.json "
                             "again from its log.npz (metrics added since it ran)")
    parser.add_argument("--inject_failure", action="append", default=None,
                        metavar="SEED[:raise|exit|demand]",
                        help="test hook: make this seed's episode fail (see the "
                             "handover.apps.campaign package doc)")
    parser.add_argument("--quiet", action="store_true", help="warnings only")


def main(args) -> int:
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    base, name = cli.load_scenario_from_args(args)
    config = LoadCampaignConfig(filename=args.campaign_file, name=args.campaign_name)
    out = cli.check_output_folder(args.out or f"out/campaign_{name}")
    families = args.family or ["default"]
    inject = _parse_inject(args.inject_failure)
    if args.recompute_metrics and not args.report_only:
        raise InputError("--recompute_metrics: only with --report_only (a run computes "
                         "its episodes' metrics itself)")
    if args.report_only:
        if not (out / INFO_FILE).is_file():
            raise InputError(f"--out {str(out)!r}: no campaign there (no {INFO_FILE}); "
                             f"--report_only rewrites the report of a campaign that ran")
        summary = rewrite_report(base=base, config=config, out_dir=out,
                                 episodes=args.episodes, first_seed=args.first_seed,
                                 families=families, ablations=args.ablation or [],
                                 inject_failure=inject, recompute=args.recompute_metrics)
    else:
        with cli.StopRequest("no new episodes; the ones in flight finish and are kept "
                             "(Ctrl-C again to drop them now)") as stop:
            summary = run_campaign(
                base=base, config=config, out_dir=out, episodes=args.episodes,
                first_seed=args.first_seed, families=families,
                ablations=args.ablation or [], workers=args.workers,
                backend=args.backend, address=args.address, meshcat=args.meshcat,
                retry_failed=args.retry_failed, inject_failure=inject, stop=stop,
                base_description={"scenario_file": args.scenario_file,
                                  "scenario_name": name,
                                  "scenario_text": args.scenario_text,
                                  "duration": base.duration})
    print(json.dumps(summary["targets"], indent=2))
    print(f"wrote {out}/{TABLE_FILE}, {out}/{REPORT_FILE}")
    if summary.get("interrupted"):
        print(f"interrupted: {summary['episodes_done']} of {summary['episodes_planned']} "
              f"episodes done and kept; run the same command again (same --out {out}) to "
              f"run the rest", file=sys.stderr)
        return cli.EXIT_INTERRUPTED
    return 0
