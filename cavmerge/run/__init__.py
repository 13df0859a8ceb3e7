"""One run and what it measures: `experiment` (a scenario run into its run folder),
`metrics` (per vehicle and per run, from the step rows; also the envs' breach detector),
`steplog` (steps.csv as the run goes) and `visual` (the drawing vocabulary: state colours,
vehicle width). `metrics` and `visual` are pure; `experiment` drives `cavmerge.cosim`."""
