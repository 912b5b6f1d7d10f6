"""Training progress as a tqdm bar, the one progress style of every long command.

The CLI's ``run``, ``render``, ``evaluate``, ``reproduce`` and ``benchmark`` draw tqdm bars;
``TqdmCallback`` gives PPO training the same bar in place of SB3's rich one
(``progress_bar=True`` of ``model.learn``).
"""

from __future__ import annotations

from stable_baselines3.common.callbacks import BaseCallback


class TqdmCallback(BaseCallback):
    """A tqdm bar over environment steps, ``initial`` of ``total`` already done (a resumed
    run starts where its checkpoint left off)."""

    def __init__(self, total: int, initial: int = 0, desc: str = "train"):
        super().__init__()
        self.total, self.initial, self.desc = total, initial, desc
        self.bar = None

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=self.total, initial=self.initial, desc=self.desc, unit="step")

    def _on_step(self) -> bool:
        # one call per vectorised step: every slot took a step
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()
