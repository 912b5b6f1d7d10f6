"""``visform.train.progress.TqdmCallback``: training's progress bar is tqdm, as everywhere else."""

from __future__ import annotations

import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402

from visform.train.progress import TqdmCallback  # noqa: E402
from visform.train.vecenv import FormationVecEnv  # noqa: E402
from visform_env.scenario import load_scenario  # noqa: E402


@pytest.mark.training
def test_the_bar_counts_every_environment_step(capsys):
    venv = FormationVecEnv(load_scenario("paper_single"), 4, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, device="cpu", seed=0)
    cb = TqdmCallback(total=300, initial=72, desc="train test")
    model.learn(total_timesteps=128, callback=cb)
    assert cb.bar.n == 72 + model.num_timesteps == 72 + 128
    assert cb.bar.total == 300
    err = capsys.readouterr().err
    assert "train test" in err and "200/300" in err and "step" in err
