"""The study tools: many runs at once (`evaluation`: the one evaluation runner and its
process pool; `sweep`: a grid of runs into a sweep folder), the paper's Table I (`table`),
figures (`plot`) and the run animation (`animate`). `table`, `plot` and `animate` read
CSVs only; runs go through `cavmerge.run.experiment`."""
