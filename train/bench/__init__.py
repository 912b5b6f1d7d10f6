"""``visform bench``: the speed benchmark against the peers.

One module per job: ``run`` (the measurements of one run, the targets' inputs), ``report``
(the targets checked, the table, the README block) and ``vecenv`` (the bench's own VecEnvs:
the per-env path over PettingZoo envs, the timing wrapper).
"""
