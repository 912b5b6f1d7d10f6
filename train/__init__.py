"""PPO with the shield in the loop, evaluation, the benchmark and the speed benchmark."""

#: visform's own package, not PyPI's of the same name (checked by ``import visform``)
__visform__ = True
