"""``visform stress``: the shield's contract on a wide seeded grid of scenario variants.

One module per job: ``run`` (the grid's plan and its episodes) and ``report`` (``stress.csv``
and ``stress.md``: the grid's totals, per axis).
"""
