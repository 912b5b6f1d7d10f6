"""``visform sweep``: grids over ``TrainConfig`` and scenario fields, in-process or on Ray.

One module per job: ``run`` (the plan, the trials, resume) and ``report`` (``sweep.csv``,
``sweep.md`` and ``sweep.png`` from the trials' records).
"""
