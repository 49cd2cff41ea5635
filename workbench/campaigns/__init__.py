"""``fcpid campaign``: robustness over many plants, seeds and controllers, on Dask.

A campaign spec (TOML, see docs/campaigns.md) names the controllers, the experiments, the
noise seeds and the plants: platform files, and a grid or a seeded random sample over platform
parameters (:data:`SCALE_PARAMETERS`, or any key of the platform schema set outright). Every
case (plant, controller, seed) is one independent co-simulation (:mod:`workbench.cosim_runner`)
running the experiments in order from a restarted axis, so a case is a pure function of its
spec: the same spec gives the same table whatever the number of workers or the order they
finish in.

The image is **shared** (one image built on the nominal plant runs on every plant: the drift
case, a stale image on a changed plant) or built **per plant** (tuned by critical
proportioning, its friction identified by ``fcpid identify``'s own tests on that plant, then
built: the realistic case, identification error included). Controllers switch the image's
``flags`` as the drive does; ``oracle`` is the PID baseline plus the plant's own friction of
the previous period (the bound, emulator only).

Results stream into ``OUT/cases.csv`` as cases finish (CSV: appendable one row at a time with
the standard library, readable anywhere; Parquet would need pyarrow and cannot be appended
row by row). A rerun with the same ``--out`` reads it and runs only the cases it lacks; a case
that fails is recorded with its error and the rest go on. When every case is in, the table is
rewritten in case order and the report is written (:mod:`workbench.campaigns.report`).
"""
