"""A training env's state as data (``visform.train.envstate``): recorded mid-episode, copied into an
env the code builds from the same configuration, the copy steps on exactly as the original."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from visform.train.envstate import StateError, capture, load_arrays, restore, save_arrays  # noqa: E402
from visform.train.hparams import TrainConfig  # noqa: E402
from visform.train.ppo import make_vec_env  # noqa: E402

SHORT = ("initial.random=true", "episode.duration=1.0", "noise.pixel_std=0.5")
CHAINS = {
    "single, shielded": dict(scenario="paper_triangle", sets=SHORT, shield=True, copies=2),
    "residual + velocity": dict(scenario="paper_triangle", sets=SHORT, shield=True, copies=2,
                                policy="residual", observe="velocity"),
    "distribution": dict(scenario="visform_env/distributions/generalist.toml", groups=2,
                         copies=1, policy="residual", shield=True, sets=SHORT),
}  # fmt: skip


def _fresh(cfg: TrainConfig):
    vn = make_vec_env(cfg, cfg.scenario_config())
    vn.seed(cfg.seed)
    return vn


def _round_trip(vn) -> tuple[dict, dict]:
    """What a checkpoint stores: strict JSON and an ``.npz``, read back."""
    tree, arrays = capture(vn)
    return json.loads(json.dumps(tree, allow_nan=False)), load_arrays(save_arrays(arrays))


@pytest.mark.parametrize("chain", list(CHAINS))
def test_a_restored_env_steps_on_exactly_as_the_original(chain):
    cfg = TrainConfig(**CHAINS[chain])
    a = _fresh(cfg)
    a.reset()
    rng = np.random.default_rng(0)
    for _ in range(130):  # past episode ends (autoresets; the distribution redraws groups)
        a.step(rng.uniform(-1, 1, (a.num_envs, 2)))
    b = _fresh(cfg)
    restore(b, *_round_trip(a))
    for t in range(150):
        act = rng.uniform(-1, 1, (a.num_envs, 2))
        oa, ra, da, ia = a.step(act)
        ob, rb, db, ib = b.step(act)
        assert np.array_equal(oa, ob) and np.array_equal(ra, rb) and np.array_equal(da, db), t
        assert [sorted(i) for i in ia] == [sorted(i) for i in ib], t
    np.testing.assert_array_equal(a.obs_rms.mean, b.obs_rms.mean)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert a.venv.violations == b.venv.violations and a.venv.cost == b.venv.cost
    if chain == "distribution":
        assert a.venv.venv.redraws == b.venv.venv.redraws > 0


def test_a_recording_that_does_not_fit_is_refused_naming_the_attribute():
    cfg = TrainConfig(**CHAINS["single, shielded"])
    a = _fresh(cfg)
    a.reset()
    tree, arrays = _round_trip(a)
    other = TrainConfig(**{**CHAINS["single, shielded"], "scenario": "paper_single"})
    with pytest.raises(StateError, match="another scenario|recorded"):
        restore(_fresh(other), tree, arrays)
    bad = json.loads(json.dumps(tree))
    bad["attrs"]["venv"]["obj"] = "os.system"  # a class name is checked, never resolved
    with pytest.raises(StateError, match=r"env.venv: os.system recorded"):
        restore(_fresh(cfg), bad, arrays)
    bad = json.loads(json.dumps(tree))
    bad["attrs"]["__class__"] = {"v": "x"}
    with pytest.raises(StateError, match="refused"):
        restore(_fresh(cfg), bad, arrays)


def test_object_arrays_are_neither_written_nor_read():
    with pytest.raises(StateError, match="object array"):
        capture({"x": np.array([object()])})
    import io

    buf = io.BytesIO()
    np.savez(buf, a=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(ValueError, match="allow_pickle"):
        load_arrays(buf.getvalue())
