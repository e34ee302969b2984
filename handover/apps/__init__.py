"""What a person runs (the `handover` command's subcommands and the
benchmarks): `run`, `live`, `compare`, `campaign` (a package: the
randomization, the episodes, the workers, the executor, the runner, the
report and the command), `gtmr_demo`, `figures`, and `bench` (`bench_nmpc`,
`bench_perception`)."""
