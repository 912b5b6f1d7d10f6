"""``visform.train.bench.run`` (``visform bench``): the quick benchmark run in-process, the targets
on known numbers, the QP instances, and the command's wiring."""

from __future__ import annotations

import copy
import importlib
import importlib.metadata
import importlib.util
import json
import math
import warnings
from numbers import Real
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from typer.testing import CliRunner  # noqa: E402

import visform.train.bench.report as bench_report  # noqa: E402
import visform.train.bench.run as bench  # noqa: E402
from visform.cli import app  # noqa: E402
from visform.train.bench.report import format_table, targets  # noqa: E402
from visform.train.bench.run import BenchSpec, qp_instances, run_bench  # noqa: E402

TARGETS = (
    "qp_speedup_vs_qpsolvers_clarabel",
    "qp_us_batched_n_ge_1024",
    "qp_us_batched_up_to_8_rows",
    "single_shield_vs_mpe2",
    "batched_shield_follower_steps_per_s",
    "batched_shield_vs_vmas",
    "memory_linear",
    "env_share_of_training",
    "render_follower_frames_per_s",
    "first_reproduce_vs_second",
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


@pytest.mark.slow
def test_bench_json_is_strict_json_with_every_section(quick):
    out, res, _ = quick
    data = _strict_json(out / "bench.json")
    for section in ("machine", "spec", "qp", "env", "peers", "training", "targets"):
        assert section in data, section
    assert data["spec"]["quick"] is True
    assert data["qp"]["exact_batched_us"].keys() == {"1", "64", "1024"}
    assert data["qp"]["m_rows"]["ns_per_qp"].keys() == {"2", "4", "8"}
    assert data["machine"]["versions"]["numba"] == importlib.metadata.version("numba")
    assert data["env"]["batched_follower_steps_per_s"].keys() == {"1", "64", "256"}
    assert data["training"]["batched"]["steps"] >= BenchSpec.make(True).ppo_steps


@pytest.mark.slow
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


def _spread_scenario() -> str | None:
    """The MPE2 spread scenario that imports here (what the bench must then have measured)."""
    for name in bench.MPE2_SPREAD:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                importlib.import_module(f"mpe2.{name}")
        except ImportError:
            continue
        return name
    return None


@pytest.mark.slow
def test_bench_measured_mpe2_when_its_spread_scenario_imports(quick):
    _, res, lines = quick
    peer = res["peers"]["mpe2"]
    name = _spread_scenario()
    if name is None:
        assert peer is None
        pytest.skip("no MPE2 spread scenario importable here")
    assert peer["scenario"] == name
    assert peer["version"] == importlib.metadata.version("mpe2")
    assert math.isfinite(peer["steps_per_s"]) and peer["steps_per_s"] > 0
    ratio = res["targets"]["single_shield_vs_mpe2"]
    assert math.isfinite(ratio["value"]) and ratio["peer"] == f"mpe2 {peer['version']} {name}"
    assert f"mpe2 {peer['version']} {name}" in lines[-1] and "nan" not in lines[-1]


@pytest.mark.slow
def test_bench_measured_vmas_when_it_imports(quick):
    _, res, _ = quick
    peer = res["peers"]["vmas"]
    if importlib.util.find_spec("vmas") is None:
        assert peer is None
        pytest.skip("VMAS is not installed here")
    assert peer["version"] == importlib.metadata.version("vmas")
    assert peer["scenario"] == "simple_spread" and peer["device"] == "cpu"
    assert math.isfinite(peer["agent_steps_per_s"]) and peer["agent_steps_per_s"] > 0
    assert math.isfinite(res["targets"]["batched_shield_vs_vmas"]["value"])


def _fake_mpe2(monkeypatch, version: str, scenarios: dict[str, object]) -> None:
    """An installed mpe2 of ``version`` whose only spread modules are ``scenarios``."""
    import sys
    import types

    monkeypatch.setattr(bench, "_installed_version", lambda d: version if d == "mpe2" else None)
    monkeypatch.setitem(sys.modules, "mpe2", types.ModuleType("mpe2"))
    for name in bench.MPE2_SPREAD:
        if name in scenarios:
            monkeypatch.setitem(sys.modules, f"mpe2.{name}", scenarios[name])
        else:
            monkeypatch.setitem(sys.modules, f"mpe2.{name}", None)  # import raises


def test_mpe2_without_a_spread_scenario_is_an_error_not_a_nan(monkeypatch):
    _fake_mpe2(monkeypatch, "9.9.0", {})
    with pytest.raises(bench.PeerError, match=r"mpe2 9\.9\.0 .*simple_spread_v4.*simple_spread_v3"):
        bench.bench_mpe2(repeats=1)


def test_older_mpe2_is_measured_on_v3(monkeypatch):
    import types

    v3 = types.ModuleType("mpe2.simple_spread_v3")
    monkeypatch.setattr(bench, "_parallel_env_rate", lambda env, acts, repeats, n: 1234.0)
    monkeypatch.setattr(bench, "_parallel_env_core_us", lambda env, acts, n: 500.0)

    class _Env:
        possible_agents = ["agent_0"]

        def reset(self, seed=None):
            return {}, {}

        def action_space(self, agent):
            import gymnasium

            return gymnasium.spaces.Box(-1, 1, (2,))

    v3.parallel_env = lambda **kw: _Env()
    _fake_mpe2(monkeypatch, "1.0.1", {"simple_spread_v3": v3})
    peer = bench.bench_mpe2(repeats=1)
    assert peer == {"package": "mpe2", "version": "1.0.1", "scenario": "simple_spread_v3",
                    "steps_per_s": 1234.0, "core_us_per_step": 500.0}  # fmt: skip


def test_an_installed_peer_that_fails_is_an_error_naming_it(monkeypatch):
    import types

    v4 = types.ModuleType("mpe2.simple_spread_v4")

    def broken(**kw):
        raise RuntimeError("no display")

    v4.parallel_env = broken
    _fake_mpe2(monkeypatch, "1.2.0", {"simple_spread_v4": v4})
    with pytest.raises(bench.PeerError, match="mpe2 1.2.0 simple_spread_v4 .*RuntimeError: no dis"):
        bench.bench_mpe2(repeats=1)


def test_cli_bench_reports_a_peer_error_in_one_line(monkeypatch, tmp_path):
    def fail(*a, **k):
        raise bench.PeerError("mpe2 9.9.0 is installed but has none of simple_spread_v4")

    monkeypatch.setattr(bench, "run_bench", fail)
    r = CliRunner().invoke(app, ["bench", "--quick", "--out", str(tmp_path)])
    assert r.exit_code == 2
    assert "error: mpe2 9.9.0 is installed" in r.output and "Traceback" not in r.output


@pytest.mark.slow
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
            "m_rows": {"instances": 4096, "ns_per_qp": {"2": 250.0, "4": 500.0, "8": 1000.0},
                       "relaxed_share": {"2": 0.25, "4": 0.25, "8": 0.5}},  # fmt: skip
        },
        "env": {
            "scenario": "paper_triangle",
            "followers": 2,
            "single_steps_per_s": {"bare": 8000.0, "shield": 3000.0},  # 3000 / 1000 = 3
            "batched_follower_steps_per_s": {
                "64": {"bare": 1e6, "shield": 5e5},
                "4096": {"bare": 8e6, "shield": 4e6},
                "16384": {"bare": 16e6, "shield": 8e6},  # 4096 is the reference, not the max
            },
            "bytes_per_copy_robot": {"64": 400.0, "4096": 100.0, "16384": 200.0},  # 200/100
        },
        "peers": {
            "mpe2": {"package": "mpe2", "version": "1.2.0", "scenario": "simple_spread_v4",
                     "steps_per_s": 1000.0},
            "vmas": {"package": "vmas", "version": "1.5.2", "scenario": "simple_spread",
                     "device": "cpu", "num_envs": 1024, "agent_steps_per_s": 2e6},  # 4e6/2e6
        },  # fmt: skip
        "training": {
            "batched": {"steps_per_s": 3000.0, "env_share": 0.1},
            "per_env": {"steps_per_s": 1000.0, "env_share": 0.5},
            "speedup": 3.0,
        },
        "render": {"median": 5000.0, "min": 4000.0, "max": 6000.0, "per_cpu_s": 2600.0,
                   "frames": 2048, "threads": 2, "width": 84, "height": 84, "color": "gray"},
        "reproduce": {"measured": True, "first_over_second_wall": 2.0,
                      "first": {"notice": True, "wall_s": 8.0, "compile_s": 3.0, "compiles": 2,
                                "slowest": [["_filter_span_few", 2.0], ["_track_span", 1.0]]},
                      "second": {"notice": False, "wall_s": 4.0}},  # fmt: skip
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
    assert t["qp_us_batched_up_to_8_rows"]["value"] == 1.0
    assert t["single_shield_vs_mpe2"]["value"] == 3.0
    assert t["batched_shield_follower_steps_per_s"]["B"] == 4096
    assert t["batched_shield_follower_steps_per_s"]["value"] == 4e6
    assert t["batched_shield_vs_vmas"]["value"] == 2.0
    assert t["memory_linear"]["ratio"] == 2.0
    assert t["env_share_of_training"]["value"] == 0.1
    assert t["render_follower_frames_per_s"]["value"] == 5000.0
    assert t["first_reproduce_vs_second"]["value"] == 2.0
    for name, entry in t.items():
        assert entry["met"] is True, name
        assert "note" not in entry  # only quick runs carry the note


@pytest.mark.parametrize(
    "path, value, failing",
    [
        ("qp/qpsolvers_clarabel_us", 49.9, {"qp_speedup_vs_qpsolvers_clarabel"}),
        ("qp/exact_batched_us/4096", 0.51, {"qp_us_batched_n_ge_1024"}),  # the worst size counts
        ("qp/m_rows/ns_per_qp/4", 1001.0, {"qp_us_batched_up_to_8_rows"}),  # the worst counts
        ("env/single_steps_per_s/shield", 2999.0, {"single_shield_vs_mpe2"}),
        ("env/batched_follower_steps_per_s/4096/shield", 3.99e6,
         {"batched_shield_follower_steps_per_s", "batched_shield_vs_vmas"}),
        ("peers/vmas/agent_steps_per_s", 2.01e6, {"batched_shield_vs_vmas"}),
        ("env/bytes_per_copy_robot/16384", 201.0, {"memory_linear"}),
        ("env/bytes_per_copy_robot/16384", 49.0, {"memory_linear"}),
        ("training/batched/env_share", 0.2, {"env_share_of_training"}),  # strictly below 0.2
        ("render/median", 4999.0, {"render_follower_frames_per_s"}),
        ("reproduce/first_over_second_wall", 2.01, {"first_reproduce_vs_second"}),
        ("reproduce/measured", False, {"first_reproduce_vs_second"}),  # not measured: not met
        ("render", None, {"render_follower_frames_per_s"}),  # no OpenCV: not met
    ],
)  # fmt: skip
def test_targets_just_beyond_their_thresholds(path, value, failing):
    t = targets(_with(_result(), path, value), FULL)
    assert {name for name, entry in t.items() if not entry["met"]} == failing


def test_memory_ratio_at_the_lower_bound():
    t = targets(_with(_result(), "env/bytes_per_copy_robot/16384", 50.0), FULL)
    assert t["memory_linear"]["ratio"] == 0.5 and t["memory_linear"]["met"] is True


def test_targets_without_the_peers():
    res = _with(_result(), "peers/mpe2", None)
    res = _with(res, "peers/vmas", None)
    t = targets(res, FULL)
    for name in ("single_shield_vs_mpe2", "batched_shield_vs_vmas"):
        assert t[name]["met"] is False and math.isnan(t[name]["value"])
    assert t["qp_speedup_vs_qpsolvers_clarabel"]["met"] is True
    res["targets"] = t
    table = format_table(res)
    assert "mpe2 not installed" in table and "vmas not installed" in table


def test_targets_fall_back_to_the_largest_size():
    res = _with(_result(), "qp/exact_batched_us", {"1": 4.0, "64": 0.25})
    rates = {"64": {"bare": 1e6, "shield": 5e5}, "256": {"bare": 1e6, "shield": 5e6}}
    res = _with(res, "env/batched_follower_steps_per_s", rates)
    t = targets(res, BenchSpec.make(True))
    assert t["qp_speedup_vs_qpsolvers_clarabel"]["value"] == 200.0  # 50 / 0.25 (N = 64)
    assert math.isnan(t["qp_us_batched_n_ge_1024"]["value"])  # nothing >= 1024 measured
    assert t["qp_us_batched_n_ge_1024"]["met"] is False
    assert t["batched_shield_follower_steps_per_s"]["B"] == 256
    assert t["batched_shield_follower_steps_per_s"]["value"] == 5e6
    assert all("quick mode" in e["note"] for e in t.values())
    assert all(isinstance(e["met"], bool) for e in t.values())


def test_format_table_reads_a_result():
    res = _result()
    res["env"]["bytes_per_copy_robot"] = {"64": 100.0, "4096": 100.0}
    res["targets"] = targets(_with(res, "training/batched/env_share", 0.5), FULL)
    table = format_table(res)
    assert "NOT met" in table and "env_share_of_training" in table
    assert "x3.00" in table
    assert "mpe2 1.2.0 simple_spread_v4 1,000 steps/s" in table
    assert "vmas 1.5.2 simple_spread 2,000,000 agent-steps/s" in table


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


@pytest.mark.slow
def test_bench_qp_with_small_sizes():
    spec = BenchSpec(quick=True, repeats=1, batch_sizes=(1, 8), qp_sizes=(1, 64))
    out = bench.bench_qp(spec)
    assert out["exact_batched_us"].keys() == {"1", "64"}


# ----------------------------------------------------------------------------- the command


def test_cli_bench_quick_runs_the_quick_spec(tmp_path, monkeypatch):
    """The command's wiring (the real quick run is the ``quick`` fixture above; a second one
    through the CLI would double this file's time)."""
    seen = {}

    def fake(spec, out, log=print, progress=None):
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


# ----------------------------------------------------------------------------- README


def test_update_readme_replaces_only_the_generated_block(tmp_path):
    res = _result()
    res["targets"] = targets(res, FULL)
    readme = tmp_path / "README.md"
    begin, end = bench_report.README_BEGIN, bench_report.README_END
    readme.write_text(f"intro\n{begin}\nold figures\n{end}\nafter\n")
    bench_report.update_readme(res, readme)
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("after\n")
    assert "old figures" not in text
    assert "mpe2 1.2.0 simple_spread_v4 1,000 steps/s" in text and "targets:" in text
    bench_report.update_readme(res, readme)  # idempotent: the block is found again
    assert readme.read_text() == text


def test_the_performance_page_holds_the_generated_block():
    """``visform bench --readme docs/performance.md`` (the page's own command) finds its block
    there, once (the README links to the page instead of carrying the figures)."""
    root = Path(__file__).resolve().parent.parent
    page = root / "docs" / "performance.md"
    head, tail = bench_report.readme_parts(page)
    text = page.read_text(encoding="utf-8")
    assert text.count(bench_report.README_BEGIN) == 1 and text.count(bench_report.README_END) == 1
    assert "--readme docs/performance.md" in head and "targets:" in text
    assert bench_report.README_BEGIN not in (root / "README.md").read_text(encoding="utf-8")


def test_update_readme_without_the_block_names_the_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("no block here\n")
    with pytest.raises(ValueError, match="no generated bench block"):
        bench_report.update_readme(_result(), readme)


def test_cli_bench_checks_the_readme_before_the_run(monkeypatch, tmp_path):
    def never(*a, **k):
        raise AssertionError("the bench ran although the README has no block")

    monkeypatch.setattr(bench, "run_bench", never)
    readme = tmp_path / "README.md"
    readme.write_text("no block\n")
    r = CliRunner().invoke(app, ["bench", "--quick", "--out", str(tmp_path / "b"), "--readme",
                                 str(readme)])  # fmt: skip
    assert r.exit_code == 2
    assert "no generated bench block" in r.output and "Traceback" not in r.output
