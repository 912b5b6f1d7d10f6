"""The versioned entry point ``visform_env.visform_v0`` and the face package ``visform``."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from pettingzoo.utils.conversions import parallel_to_aec_wrapper

import visform
import visform_env
from visform_env import visform_v0
from visform_env.parallel import FormationEnv


@pytest.mark.parametrize("name", ["paper_single", "paper_triangle"])
def test_visform_v0_parallel_env_passes_pettingzoo_parallel_api_test(pz_test, name):
    pz_test.parallel_api_test(visform_v0.parallel_env(name), num_cycles=40)


# the robots keep the paper's names R1..RN, not PettingZoo's suggested ``<name>_<n>``
@pytest.mark.filterwarnings("ignore:We recommend agents to be named:UserWarning")
def test_visform_v0_aec_forms_pass_pettingzoo_api_test(pz_test):
    pz_test.api_test(visform_v0.env("paper_triangle", max_cycles=20), num_cycles=20)
    raw = visform_v0.raw_env("paper_triangle", max_cycles=20)
    assert isinstance(raw, parallel_to_aec_wrapper)
    assert isinstance(raw.unwrapped, FormationEnv)
    assert raw.metadata["name"] == "visform_v0"


def test_visform_v0_is_todays_env():
    a, b = visform_v0.parallel_env("paper_triangle"), visform_env.parallel_env("paper_triangle")
    oa, _ = a.reset(seed=4)
    ob, _ = b.reset(seed=4)
    for agent in a.agents:
        np.testing.assert_array_equal(oa[agent], ob[agent])
    act = {agent: np.array([0.3, -0.2], np.float32) for agent in a.agents}
    sa, sb = a.step(act), b.step(act)
    for agent in a.possible_agents:
        np.testing.assert_array_equal(sa[0][agent], sb[0][agent])
        assert sa[1][agent] == sb[1][agent]


def test_the_face_exports_the_top_level_api():
    assert visform.parallel_env is visform_env.parallel_env
    assert visform.env is visform_env.env
    assert isinstance(visform.parallel_env("paper_single"), FormationEnv)
    assert visform.load_scenario("paper_single").name == "paper_single"
    assert "paper_triangle" in visform.list_scenarios()
    assert issubclass(visform.ConfigError, ValueError)
    with pytest.raises(visform.ConfigError, match="leader.speed"):
        visform.load_scenario("paper_single", {"leader.speed": -1.0})
    shielded = visform.SafetyShield(visform.parallel_env("paper_triangle"))
    assert isinstance(shielded.filter, visform.SafetyFilter)
    batched = visform.BatchedSafetyShield(visform.BatchedFormationEnv("paper_triangle", 2))
    assert isinstance(batched.filter, visform.SafetyFilter)
    assert visform.NominalController.__module__ == "visform.baselines.nominal"
    assert visform.Formation.__module__ == "visform_env.formation"
    assert callable(visform.cli.main)
    assert set(visform.__all__) <= set(dir(visform))
    assert set(visform.__all__) == {*visform._EXPORTS, "__version__"}


def test_every_public_name_resolves_on_first_use():
    """The face is lazy: ``import visform`` imports no layer above ``visform_env`` nor the CLI,
    and each name of ``__all__`` then imports its module and is that module's object."""
    code = (
        "import sys, importlib, visform\n"
        "print(sorted(m for m in sys.modules if m.startswith(('visform.', 'safety', 'baselines',"
        " 'train', 'typer'))))\n"
        "for name, module in visform._EXPORTS.items():\n"
        "    value = getattr(visform, name)\n"
        "    mod = importlib.import_module(module)\n"
        "    assert value is (mod if name == 'cli' else getattr(mod, name)), name\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.splitlines() == ["['visform._layers', 'visform._version']", "ok"]
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        visform.nothing  # noqa: B018


def test_version_is_the_distributions():
    parts = visform.__version__.split(".")
    assert len(parts) >= 2 and parts[0].isdigit(), visform.__version__


@pytest.mark.slow
def test_import_visform_does_not_import_torch():
    code = "import sys, visform; print('torch' in sys.modules, 'stable_baselines3' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


@pytest.mark.slow
def test_python_dash_m_visform_runs_the_cli():
    out = subprocess.run(
        [sys.executable, "-m", "visform", "scenarios"], capture_output=True, text=True, check=True
    )
    assert "paper_triangle" in out.stdout
