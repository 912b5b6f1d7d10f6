"""``train.bench`` (``visform bench``): the quick benchmark run in-process, the targets on
known numbers, the QP instances, and the command's wiring."""

from __future__ import annotations

import copy
import json
import math
from numbers import Real

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from typer.testing import CliRunner  # noqa: E402

import train.bench as bench  # noqa: E402
from train.bench import BenchSpec, format_table, qp_instances, run_bench, targets  # noqa: E402
from visform.cli import app  # noqa: E402

TARGETS = (
    "qp_speedup_vs_qpsolvers_clarabel",
    "qp_us_batched_n_ge_1024",
    "single_shield_vs_mpe2",
    "batched_shield_follower_steps_per_s",
    "batched_shield_vs_vmas",
    "memory_linear",
    "env_share_of_training",
)


def _strict_json(path):
    def reject(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=reject)


def _numbers(tree, path=""):
    """Every number in a nested dict/list, with its path (bools excluded)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _numbers(v, f"{path}[{i}]")
    elif isinstance(tree, Real) and not isinstance(tree, bool):
        yield path, tree


# ----------------------------------------------------------------------------- the quick run


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    lines: list[str] = []
    res = run_bench(BenchSpec.make(quick=True), out, log=lines.append)
    return out, res, lines


def test_bench_json_is_strict_json_with_every_section(quick):
    out, res, _ = quick
    data = _strict_json(out / "bench.json")
    for section in ("machine", "spec", "qp", "env", "peers", "training", "targets"):
        assert section in data, section
    assert data["spec"]["quick"] is True
    assert data["qp"]["exact_batched_us"].keys() == {"1", "64", "1024"}
    assert data["env"]["batched_follower_steps_per_s"].keys() == {"1", "64", "256"}
    assert data["training"]["batched"]["steps"] >= BenchSpec.make(True).ppo_steps


@pytest.mark.parametrize("section", ["qp", "env", "training"])
def test_bench_figures_are_positive_and_finite(quick, section):
    _, res, _ = quick
    found = list(_numbers(res[section]))
    assert found
    for path, v in found:
        assert math.isfinite(v) and v > 0, (section + path, v)
    if section == "training":
        for path in ("batched", "per_env"):
            assert 0 < res["training"][path]["env_share"] < 1


def test_bench_peers_are_positive_when_installed(quick):
    _, res, _ = quick
    peers = res["peers"]
    assert set(peers) == {"mpe2_simple_spread_steps_per_s", "vmas_simple_spread_agent_steps_per_s"}
    for name, module in (("mpe2_simple_spread_steps_per_s", "mpe2"),
                         ("vmas_simple_spread_agent_steps_per_s", "vmas")):  # fmt: skip
        try:
            __import__(module)
        except ImportError:
            assert peers[name] is None
            continue
        assert math.isfinite(peers[name]) and peers[name] > 0, name


def test_bench_targets_are_all_there_with_a_bool(quick):
    out, res, lines = quick
    data = _strict_json(out / "bench.json")
    for t in (res["targets"], data["targets"]):
        assert tuple(t) == TARGETS
        for name, entry in t.items():
            assert isinstance(entry["met"], bool), name
            assert entry["target"], name
            assert "quick mode" in entry["note"], name
    table = lines[-1]
    assert "targets:" in table
    for name in TARGETS:
        assert name in table


# ----------------------------------------------------------------------------- targets()


def _result() -> dict:
    """A result with every target exactly at its threshold (each division exact in binary)."""
    return {
        "qp": {
            "exact_scalar_us": 1.0,
            "exact_batched_us": {"1": 4.0, "64": 1.0, "1024": 0.5},
            "qpsolvers_clarabel_us": 50.0,  # 50 / 0.5 = 100
            "clarabel_direct_us": 20.0,
        },
        "env": {
            "scenario": "paper_triangle",
            "followers": 2,
            "single_steps_per_s": {"bare": 8000.0, "shield": 2000.0},  # 2000 / 1000 = 2
            "batched_follower_steps_per_s": {
                "64": {"bare": 1e6, "shield": 5e5},
                "4096": {"bare": 4e6, "shield": 2e6},
                "16384": {"bare": 8e6, "shield": 4e6},  # 4096 is the reference, not the max
            },
            "bytes_per_copy_robot": {"64": 400.0, "4096": 100.0, "16384": 200.0},  # 200/100
        },
        "peers": {
            "mpe2_simple_spread_steps_per_s": 1000.0,
            "vmas_simple_spread_agent_steps_per_s": 1e6,  # 2e6 / 1e6 = 2
        },
        "training": {
            "batched": {"steps_per_s": 3000.0, "env_share": 0.1},
            "per_env": {"steps_per_s": 1000.0, "env_share": 0.5},
            "speedup": 3.0,
        },
    }


def _with(res: dict, path: str, value) -> dict:
    res = copy.deepcopy(res)
    *head, last = path.split("/")
    node = res
    for key in head:
        node = node[key]
    node[last] = value
    return res


FULL = BenchSpec()


def test_targets_at_their_thresholds():
    t = targets(_result(), FULL)
    assert tuple(t) == TARGETS
    assert t["qp_speedup_vs_qpsolvers_clarabel"]["value"] == 100.0
    assert t["qp_us_batched_n_ge_1024"]["value"] == 0.5
    assert t["single_shield_vs_mpe2"]["value"] == 2.0
    assert t["batched_shield_follower_steps_per_s"]["B"] == 4096
    assert t["batched_shield_follower_steps_per_s"]["value"] == 2e6
    assert t["batched_shield_vs_vmas"]["value"] == 2.0
    assert t["memory_linear"]["ratio"] == 2.0
    assert t["env_share_of_training"]["value"] == 0.1
    for name, entry in t.items():
        assert entry["met"] is True, name
        assert "note" not in entry  # only quick runs carry the note


@pytest.mark.parametrize(
    "path, value, failing",
    [
        ("qp/qpsolvers_clarabel_us", 49.9, {"qp_speedup_vs_qpsolvers_clarabel"}),
        ("qp/exact_batched_us/4096", 0.51, {"qp_us_batched_n_ge_1024"}),  # the worst size counts
        ("env/single_steps_per_s/shield", 1999.0, {"single_shield_vs_mpe2"}),
        ("env/batched_follower_steps_per_s/4096/shield", 1.99e6,
         {"batched_shield_follower_steps_per_s", "batched_shield_vs_vmas"}),
        ("peers/vmas_simple_spread_agent_steps_per_s", 1.01e6, {"batched_shield_vs_vmas"}),
        ("env/bytes_per_copy_robot/16384", 201.0, {"memory_linear"}),
        ("env/bytes_per_copy_robot/16384", 49.0, {"memory_linear"}),
        ("training/batched/env_share", 0.2, {"env_share_of_training"}),  # strictly below 0.2
    ],
)  # fmt: skip
def test_targets_just_beyond_their_thresholds(path, value, failing):
    t = targets(_with(_result(), path, value), FULL)
    assert {name for name, entry in t.items() if not entry["met"]} == failing


def test_memory_ratio_at_the_lower_bound():
    t = targets(_with(_result(), "env/bytes_per_copy_robot/16384", 50.0), FULL)
    assert t["memory_linear"]["ratio"] == 0.5 and t["memory_linear"]["met"] is True


def test_targets_without_the_peers():
    res = _with(_result(), "peers/mpe2_simple_spread_steps_per_s", None)
    res = _with(res, "peers/vmas_simple_spread_agent_steps_per_s", None)
    t = targets(res, FULL)
    for name in ("single_shield_vs_mpe2", "batched_shield_vs_vmas"):
        assert t[name]["met"] is False and math.isnan(t[name]["value"])
    assert t["qp_speedup_vs_qpsolvers_clarabel"]["met"] is True


def test_targets_fall_back_to_the_largest_size():
    res = _with(_result(), "qp/exact_batched_us", {"1": 4.0, "64": 0.25})
    rates = {"64": {"bare": 1e6, "shield": 5e5}, "256": {"bare": 1e6, "shield": 3e6}}
    res = _with(res, "env/batched_follower_steps_per_s", rates)
    t = targets(res, BenchSpec.make(True))
    assert t["qp_speedup_vs_qpsolvers_clarabel"]["value"] == 200.0  # 50 / 0.25 (N = 64)
    assert math.isnan(t["qp_us_batched_n_ge_1024"]["value"])  # nothing >= 1024 measured
    assert t["qp_us_batched_n_ge_1024"]["met"] is False
    assert t["batched_shield_follower_steps_per_s"]["B"] == 256
    assert t["batched_shield_follower_steps_per_s"]["value"] == 3e6
    assert all("quick mode" in e["note"] for e in t.values())
    assert all(isinstance(e["met"], bool) for e in t.values())


def test_format_table_reads_a_result():
    res = _result()
    res["env"]["bytes_per_copy_robot"] = {"64": 100.0, "4096": 100.0}
    res["targets"] = targets(_with(res, "training/batched/env_share", 0.5), FULL)
    table = format_table(res)
    assert "NOT met" in table and "env_share_of_training" in table
    assert "x3.00" in table


# ----------------------------------------------------------------------------- QP instances


def test_qp_instances_are_deterministic():
    a, b = qp_instances(64, seed=3), qp_instances(64, seed=3)
    assert a.keys() == b.keys() == {"u_nom", "A", "b", "lb", "ub"}
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    c = qp_instances(64, seed=4)
    assert not np.array_equal(a["A"], c["A"])
    # a prefix of a larger draw is not promised, but the shapes and ranges are
    assert a["u_nom"].shape == (64, 2) and a["A"].shape == (64, 2, 2) and a["b"].shape == (64, 2)
    assert np.all(np.abs(a["u_nom"]) <= 1.2 * a["ub"])
    np.testing.assert_array_equal(a["lb"], -a["ub"])
    big = qp_instances(4096)
    assert np.mean(np.any(np.abs(big["u_nom"]) > big["ub"], axis=1)) > 0  # some off the box


def test_bench_spec_make():
    assert BenchSpec.make(False) == BenchSpec()
    q = BenchSpec.make(True)
    assert q.quick and q.repeats < BenchSpec().repeats
    assert max(q.qp_sizes) < max(BenchSpec().qp_sizes)
    assert q.ppo_steps < BenchSpec().ppo_steps


def test_bench_qp_with_small_sizes():
    spec = BenchSpec(quick=True, repeats=1, batch_sizes=(1, 8), qp_sizes=(1, 64))
    out = bench.bench_qp(spec)
    assert out["exact_batched_us"].keys() == {"1", "64"}


# ----------------------------------------------------------------------------- the command


def test_cli_bench_quick_runs_the_quick_spec(tmp_path, monkeypatch):
    """The command's wiring (the real quick run is the ``quick`` fixture above; a second one
    through the CLI would double this file's time)."""
    seen = {}

    def fake(spec, out, log=print):
        seen.update(spec=spec, out=out)
        log("table")
        return {}

    monkeypatch.setattr(bench, "run_bench", fake)
    res = CliRunner().invoke(app, ["bench", "--quick", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert seen["spec"] == BenchSpec.make(True) and seen["out"] == tmp_path
    assert "table" in res.stdout and f"wrote {tmp_path}/bench.json" in res.stdout
    res = CliRunner().invoke(app, ["bench", "--out", str(tmp_path)])
    assert res.exit_code == 0 and seen["spec"] == BenchSpec()
