"""What a person runs (the `handover` command's subcommands and the
benchmarks): `run`, `live`, `compare`, `campaign` (with `campaign_report`),
`gtmr_demo`, `figures`, and `bench` (`bench_nmpc`, `bench_perception`)."""
