"""What a person runs (the `handover` command's subcommands and the
benchmarks): `run`, `live`, `compare`, `campaign` (with `campaign_report`),
`gtmr_demo`, `figures`, `bench_nmpc`, `bench_perception`."""
