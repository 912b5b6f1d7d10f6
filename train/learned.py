"""`visform learned`: the learned-policy table (issue 14): PPO, residual PPO and the safe-RL
baselines, each trained for the same steps on the same scenario distribution over several
seeds, then benchmarked with the scripted and shipped policies on every scenario.

No machinery of its own: each method is one ``visform.train.sweep.run`` (``METHODS``: the fields it
sets, one grid axis each, on one shared base ``TrainConfig``), trained into ``runs/<method>/``
(resumed: a finished trial is never retrained); each method's sweep folder is then one *seed
group* policy of ``visform.train.benchmark`` (its models split a cell's episode seeds into equal
shares, so ``E`` episodes over ``S`` seeds are ``E/S`` per seed, pooled, on the same seeds as
every other policy). The outputs are the benchmark's (``results.csv``, ``results.md``,
``cells/``...) plus ``learned.md`` / ``learned.json``: the training cost rate of every seed
(from each run's ``summary.json``), the table by scenario, and the issue's target checked.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from visform.train.stats import mean_ci
from visform_env.io import write_json, write_text
from visform_env.logs import get_logger
from visform_env.tables import markdown_table


class LearnedError(ValueError):
    """A learned-policy table that cannot run as asked (unknown method, bad counts)."""


@dataclass(frozen=True)
class Method:
    label: str
    grid: tuple[str, ...]  # TrainConfig fields, one single-valued sweep axis each
    shield: bool  # evaluated behind the shield (trained as its grid says)


METHODS: dict[str, Method] = {
    "ppo": Method("PPO", ("shield=false",), False),
    "ppo_shield": Method("PPO + shield", ("shield=true",), True),
    "residual_shield": Method("residual PPO + shield", ("policy=residual",), True),
    "residual_shield_velocity": Method(
        "residual PPO + shield, velocity obs.", ("policy=residual", "observe=velocity"), True
    ),
    "penalty": Method("PPO-penalty", ("method=penalty", "shield=false"), False),
    "lagrangian": Method("PPO-Lagrangian", ("method=lagrangian", "shield=false"), False),
    "lagrangian_shield": Method(
        "PPO-Lagrangian + shield", ("method=lagrangian", "shield=true"), True
    ),
    # issue 29: bounded authority (scale s), where the shield penalty falls, the regulariser,
    # the late-window objective, and SAC behind the same seam
    "residual_s03": Method(
        "residual PPO + shield, s=0.3", ("policy=residual", "residual_scale=0.3"), True
    ),
    "residual_s03_learned": Method(
        "residual PPO + shield, s=0.3, penalty on the learned part",
        ("policy=residual", "residual_scale=0.3", "shield_penalty_on=learned"), True,
    ),
    "residual_s03_nopenalty": Method(
        "residual PPO + shield, s=0.3, no shield penalty",
        ("policy=residual", "residual_scale=0.3", "shield_penalty=0.0"), True,
    ),
    "residual_s03_l2": Method(
        "residual PPO + shield, s=0.3, l2=1",
        ("policy=residual", "residual_scale=0.3", "residual_l2=1.0"), True,
    ),
    "residual_s03_late": Method(
        "residual PPO + shield, s=0.3, learned penalty, late weight 1",
        ("policy=residual", "residual_scale=0.3", "shield_penalty_on=learned", "late_weight=1.0"),
        True,
    ),
    "sac_residual_shield": Method(
        "residual SAC + shield", ("algorithm=sac", "policy=residual"), True
    ),
}  # fmt: skip
#: What ``visform learned`` trains unless told (issue 14's table); the rest are issue 29's
#: ablations, trained with ``--methods``.
DEFAULT_METHODS = ("ppo", "ppo_shield", "residual_shield", "residual_shield_velocity",
                   "penalty", "lagrangian", "lagrangian_shield")  # fmt: skip
#: Ablations: method with an option -> the same method without it.
ABLATIONS = {
    "residual_shield_velocity": "residual_shield",
    "residual_s03": "residual_shield",
    "residual_s03_learned": "residual_s03",
    "residual_s03_nopenalty": "residual_s03",
    "residual_s03_l2": "residual_s03",
    "residual_s03_late": "residual_s03_learned",
    "sac_residual_shield": "residual_shield",
}
#: The scripted and shipped policies the methods are set against, with their table labels.
REFERENCES = {
    "nominal": "nominal",
    "cbf": "nominal + shield (cbf)",
    "generalist": "generalist (shipped)",
    "generalist+shield": "generalist + shield (shipped)",
}
#: The recipe of the generalist shipped before issue 29 (generalist.toml, lr 1e-4), shared by
#: every method; kept so the table's trials keep their keys (the generalist shipped since is
#: trained on covering.toml with the recipe of train/models/README.md).
HP = (
    "groups=8",
    "copies=2",
    "batch_size=1408",
    "learning_rate=1e-4",
    "log_std_init=-1.5",
    "eval_every=0",
    "checkpoint_every=0",
    "eval_episodes=4",
)
#: Table columns: (metric, heading).
COLUMNS = (
    ("final_formation_error", "final error (m)"),
    ("late_formation_error", "late error (m)"),
    ("rms_formation_error", "RMS error (m)"),
    ("return", "return"),
    ("episode_cost", "episode cost"),
    ("intervention_rate", "interventions"),
    ("violation_fraction", "out of view"),
    ("collisions", "collisions"),
)


@dataclass(frozen=True)
class LearnedSpec:
    methods: tuple[str, ...] = DEFAULT_METHODS
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    timesteps: int = 300_000
    distribution: str = "visform_env/distributions/generalist.toml"
    hp: tuple[str, ...] = HP
    sets: tuple[str, ...] = ("initial.random=true",)
    scenarios: tuple[str, ...] = ()  # () : every bundled scenario
    heldout: str | None = "docs/heldout"  # a folder of held-out formations (*.toml)
    episodes: int = 20
    references: tuple[str, ...] = tuple(REFERENCES)

    def __post_init__(self) -> None:
        for name in ("methods", "seeds", "hp", "sets", "scenarios", "references"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise LearnedError(
                f"methods: unknown {unknown or 'none given'}; valid: {', '.join(METHODS)}"
            )
        if len(set(self.methods)) != len(self.methods):
            raise LearnedError(f"methods: one given twice in {list(self.methods)}")
        if not self.seeds or self.episodes % len(self.seeds):
            raise LearnedError(
                f"episodes: {self.episodes} is not a multiple of the {len(self.seeds)} seeds "
                "(every seed's model runs the same number of the episodes)"
            )


def _scenarios(spec: LearnedSpec) -> list[str]:
    from visform_env.scenario import list_scenarios

    out = list(spec.scenarios) or list(list_scenarios())
    if spec.heldout is not None:
        found = sorted(Path(spec.heldout).glob("*.toml"))
        if not found:
            raise LearnedError(f"heldout: no *.toml formation in {spec.heldout!r}")
        out += [str(p) for p in found]
    return out


def sweep_specs(spec: LearnedSpec) -> dict[str, Any]:
    """Each method's ``SweepSpec`` (validated: a bad field or value fails here)."""
    from visform.train.hparams import train_config_from
    from visform.train.sweep.run import SweepSpec

    base = train_config_from(
        None, scenario=spec.distribution, shield=True, timesteps=spec.timesteps,
        sets=list(spec.sets), hp=spec.hp,
    )  # fmt: skip
    return {m: SweepSpec(METHODS[m].grid, spec.seeds, base) for m in spec.methods}


def policy_names(spec: LearnedSpec, runs: Path) -> dict[str, str]:
    """Benchmark policy name -> table label: references, then each method's seed group."""
    names = {r: REFERENCES.get(r, r) for r in spec.references}
    for m in spec.methods:
        names[str(Path(runs) / m) + ("+shield" if METHODS[m].shield else "")] = METHODS[m].label
    return names


def training_record(runs: Path, method: str) -> dict[str, Any]:
    """Per seed and pooled: steps, wall time, train cost and violation rates (``summary.json``
    of each trial of the method's sweep)."""
    import json

    from visform.train.policy import ModelError, run_config
    from visform.train.registry import seed_group_runs

    folder = Path(runs) / method
    seeds = []
    for path, _ in seed_group_runs(str(folder), folder):  # the benchmark's order, not hashed
        s = json.loads((path.parent / "summary.json").read_text())
        data = run_config(path)
        if not isinstance(data, dict) or not isinstance(data.get("train"), dict):
            raise ModelError(f"{str(path.parent / 'config.json')!r}: no training config (a "
                             "'train' table) beside the model")  # fmt: skip
        c = data["train"]
        seeds.append(
            {
                "seed": c["seed"],
                "timesteps": s["num_timesteps"],
                "wall_time_s": s["wall_time_s"],
                "train_cost_rate": s["train_cost_rate"],
                "train_violation_rate": s["train_violation_rate"],
                "cost_multiplier": s.get("cost_multiplier", 0.0),
                "train_violations": s["train_violations"],
                # None: a run from before training told the contract's steps apart
                "train_contract_violations": s.get("train_contract_violations"),
                "train_exact_contract_violations": s.get("train_exact_contract_violations"),
            }
        )
    pooled = {
        k: mean_ci([r[k] for r in seeds])
        for k in ("train_cost_rate", "train_violation_rate", "wall_time_s", "cost_multiplier")
    }
    return {"method": method, "label": METHODS[method].label, "seeds": seeds, "pooled": pooled}


def run_learned(
    spec: LearnedSpec,
    runs: Path,
    out: Path,
    jobs: int = 1,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train what is missing, benchmark, write ``learned.md`` / ``learned.json`` in ``out``."""
    from visform.train.benchmark import BenchmarkSpec, run_benchmark
    from visform.train.sweep.run import run_sweep

    log = log or get_logger(__name__).info
    sweeps = sweep_specs(spec)
    scenarios = _scenarios(spec)
    for m, sw in sweeps.items():  # resumed: a finished trial is never retrained
        log(f"training {m} ({len(sw.seeds)} seeds x {spec.timesteps} steps) into {runs}/{m}")
        run_sweep(sw, Path(runs) / m, resume=True, backend="local", progress=progress, log=log)
    names = policy_names(spec, runs)
    bench = BenchmarkSpec(
        scenarios=tuple(scenarios), policies=tuple(names), episodes=spec.episodes,
        sweeps=("none",), sets=spec.sets,
    )  # fmt: skip
    rows = run_benchmark(bench, out, jobs, resume, progress, log, plots=False)
    training = {m: training_record(runs, m) for m in spec.methods}
    over_seeds = {
        m: seed_intervals(Path(out), p, [s["seed"] for s in training[m]["seeds"]])
        for m in spec.methods
        for p, label in names.items() if label == METHODS[m].label
    }  # fmt: skip
    result = {
        "spec": {
            "methods": list(spec.methods), "seeds": list(spec.seeds),
            "timesteps": spec.timesteps, "distribution": spec.distribution,
            "hp": list(spec.hp), "sets": list(spec.sets), "episodes": spec.episodes,
        },
        "training": training,
        "over_seeds": over_seeds,
        "labels": names,
    }  # fmt: skip
    write_json(Path(out) / "learned.json", result)
    write_text(Path(out) / "learned.md", learned_markdown(result, rows))
    return result


#: The metrics reported with intervals over training seeds (``seed_intervals``).
SEED_METRICS = ("final_formation_error", "late_formation_error")


def seed_intervals(out: Path, policy: str, seeds: list[int]) -> dict[str, dict[str, Any]]:
    """Per scenario, for the seed group ``policy`` of the benchmark in ``out`` (its cells,
    ``out/cells``): each ``SEED_METRICS`` metric's per-training-seed means (each model runs an
    equal consecutive share of a cell's episodes, in ``seeds``' order) and their mean with a
    95% t interval over the seeds, not over the pooled episodes."""
    import json

    import numpy as np

    from visform.train.benchmark.plan import BASE

    out_: dict[str, dict[str, Any]] = {}
    for path in sorted((Path(out) / "cells").glob("*.json")):
        rec = json.loads(path.read_text())
        if rec.get("policy") != policy or rec.get("sweep") != BASE:
            continue
        episodes = rec["episodes"]
        share = len(episodes) // len(seeds)
        entry: dict[str, Any] = {"seeds": list(seeds)}
        for m in SEED_METRICS:
            per = [float(np.mean([float(e[m]) for e in episodes[i * share:(i + 1) * share]]))
                   for i in range(len(seeds))]  # fmt: skip
            entry[m] = {"per_seed": per, "mean_ci": list(mean_ci(per))}
        out_[rec["scenario"]] = entry
    return out_


def _f(x: float) -> str:
    return "–" if x != x else f"{x:.3g}"


def _ci(row: dict[str, Any], m: str) -> str:
    return f"{_f(row[f'{m}_mean'])} [{_f(row[f'{m}_ci_low'])}, {_f(row[f'{m}_ci_high'])}]"


def target_lines(rows: list[dict[str, Any]], labels: dict[str, str]) -> list[str]:
    """Issue 14's target, for every shielded policy but cbf: final error at most cbf's on every
    scenario, RMS lower, no step with a leader out of view; the unshielded policies' view
    keeping; the best policy per scenario."""
    by = {(r["scenario"], r["policy"]): r for r in rows}
    scen = list(dict.fromkeys(r["scenario"] for r in rows))
    out = []
    c = "cbf"
    shielded = [p for p in labels if p != c and any(r["shield"] for r in rows if r["policy"] == p)]
    for g in shielded if all((s, c) in by for s in scen) else ():
        fin = [s for s in scen if by[s, g]["final_formation_error_mean"]
               <= by[s, c]["final_formation_error_mean"]]  # fmt: skip
        rms = [s for s in scen if by[s, g]["rms_formation_error_mean"]
               < by[s, c]["rms_formation_error_mean"]]  # fmt: skip
        view = sum(by[s, g]["violation_fraction_mean"] > 0 for s in scen)
        met = len(fin) == len(rms) == len(scen) and view == 0
        out.append(
            f"- Target for {labels[g]} (final error <= cbf's everywhere, RMS lower, never out "
            f"of view): {'met' if met else 'not met'}. Final error at most cbf's on "
            f"{len(fin)} of {len(scen)} scenarios ({', '.join(fin) or 'none'}); RMS lower on "
            f"{len(rms)} ({', '.join(rms) or 'none'}); scenarios with out-of-view steps: {view}."
        )
    for p in labels:
        mine = [r for r in rows if r["policy"] == p]
        if mine and not any(r["shield"] for r in mine):
            v = sum(r["violation_fraction_mean"] for r in mine) / len(mine)
            e = sum(r["episode_cost_mean"] for r in mine) / len(mine)
            out.append(
                f"- {labels[p]} (no shield): out of view in {_f(v)} of the steps and episode "
                f"cost {_f(e)}, means over the {len(mine)} scenarios."
            )
    for s in scen:
        cands = [r for r in rows if r["scenario"] == s]
        best = min(cands, key=lambda r: r["final_formation_error_mean"])
        safe = [r for r in cands if r["violation_fraction_mean"] == 0]
        line = (
            f"- {s}: lowest final error {labels[best['policy']]} "
            f"({_ci(best, 'final_formation_error')} m)"
        )
        if safe:
            bs = min(safe, key=lambda r: r["final_formation_error_mean"])
            line += (
                f"; lowest never out of view: {labels[bs['policy']]} "
                f"({_f(bs['final_formation_error_mean'])} m)"
            )
        out.append(line + ".")
    return out


def ablation_lines(rows: list[dict[str, Any]], a: str, b: str, la: str, lb: str) -> list[str]:
    """Policy ``b`` (a method with an option) against ``a`` (without it), per scenario: final
    and RMS error (mean and 95% interval), the lower mean of each, and how many each wins."""
    by = {(r["scenario"], r["policy"]): r for r in rows}
    scen = [s for s in dict.fromkeys(r["scenario"] for r in rows) if (s, a) in by and (s, b) in by]
    out = [f"| scenario | final: {la} | final: {lb} | RMS: {la} | RMS: {lb} | lower final / RMS |",
           "|---|---|---|---|---|---|"]  # fmt: skip
    wins = {m: [0, 0] for m in ("final_formation_error", "rms_formation_error")}
    for s in scen:
        ra, rb = by[s, a], by[s, b]
        won = []
        for m in wins:
            first = rb[f"{m}_mean"] < ra[f"{m}_mean"]
            wins[m][first] += 1
            won.append("with" if first else "without")
        out.append(f"| {s} | {_ci(ra, 'final_formation_error')} | "
                   f"{_ci(rb, 'final_formation_error')} | {_ci(ra, 'rms_formation_error')} | "
                   f"{_ci(rb, 'rms_formation_error')} | {' / '.join(won)} |")  # fmt: skip
    (fa, fb), (qa, qb) = wins["final_formation_error"], wins["rms_formation_error"]
    out += [
        "",
        f"- Lower final error: {lb} on {fb} of {len(scen)} scenarios, {la} on {fa}; "
        f"lower RMS error: {lb} on {qb}, {la} on {qa} (means; a tie counts for {la}).",
    ]
    return out


def _contract_split(seeds: list[dict[str, Any]]) -> str:
    """``in (exact) / out`` of the training violations summed over the seeds
    (``FormationVecEnv``'s count: within the shield's contract, of them on a camera without
    pixel noise, where the promise is a certainty, and outside it; unshielded runs are all
    out), or ``–`` when a seed's run did not count them apart."""
    inside = [s["train_contract_violations"] for s in seeds]
    exact = [s["train_exact_contract_violations"] for s in seeds]
    if not seeds or any(v is None for v in inside + exact):
        return "–"
    total = sum(s["train_violations"] for s in seeds)
    return f"{sum(inside)} ({sum(exact)}) / {total - sum(inside)}"


def learned_markdown(result: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    labels, training, sp = result["labels"], result["training"], result["spec"]
    lines = [
        "# Learned policies",
        "",
        f"Every method trained on `{sp['distribution']}` for {sp['timesteps']} steps per seed, "
        f"seeds {sp['seeds']} ({', '.join('--hp ' + h for h in sp['hp'])}); each seed's model "
        f"runs {sp['episodes'] // len(sp['seeds'])} of the {sp['episodes']} episodes of a cell "
        "(pooled). Mean and 95% interval; training figures over the seeds.",
        "",
        "## Training",
        "",
        "| method | train cost rate | train violation rate | violations in (without pixel "
        "noise) / out of the shield's contract, all seeds | cost weight (final λ) | wall s/seed |",
        "|---|---|---|---|---|---|",
    ]
    for t in training.values():
        p = t["pooled"]
        cells = [f"{_f(v[0])} [{_f(v[1])}, {_f(v[2])}]" for v in (
            p["train_cost_rate"], p["train_violation_rate"], p["cost_multiplier"],
            p["wall_time_s"])]  # fmt: skip
        cells.insert(2, _contract_split(t["seeds"]))
        lines.append(f"| {t['label']} | " + " | ".join(cells) + " |")
    policies = list(labels)
    train_rate = {
        n: training[m]["pooled"]["train_cost_rate"][0]
        for n in policies for m in training if labels[n] == training[m]["label"]
    }  # fmt: skip
    scen = list(dict.fromkeys(r["scenario"] for r in rows))
    by = {(r["scenario"], r["policy"]): r for r in rows}
    lines += ["", "## Final / late / RMS formation error (m), means", ""]
    lines += ["| scenario | " + " | ".join(labels[p] for p in policies) + " |"]
    lines += ["|---" * (len(policies) + 1) + "|"]
    for s in scen:
        lines.append(f"| {s} | " + " | ".join(
            f"{_f(by[s, p]['final_formation_error_mean'])} / "
            f"{_f(by[s, p]['late_formation_error_mean'])} / "
            f"{_f(by[s, p]['rms_formation_error_mean'])}" for p in policies) + " |")  # fmt: skip
    over = result.get("over_seeds") or {}
    if over:
        methods = [m for m in over if over[m]]
        lines += ["", "## Final / late error (m) over training seeds", "",
                  f"Mean of the {len(sp['seeds'])} training seeds' own means (each over its "
                  f"{sp['episodes'] // len(sp['seeds'])} episodes of the cell), with a 95% t "
                  "interval over the seeds; the late error is the mean largest |e| over an "
                  "episode's last 5 s.", "",
                  "| scenario | " + " | ".join(training[m]["label"] for m in methods) + " |",
                  "|---" * (len(methods) + 1) + "|"]  # fmt: skip
        for sc in scen:
            cells = []
            for m in methods:
                e = over[m].get(sc)
                cells.append("–" if e is None else " / ".join(
                    "{} [{}, {}]".format(*map(_f, e[k]["mean_ci"])) for k in SEED_METRICS))
            lines.append(f"| {sc} | " + " | ".join(cells) + " |")
    lines += ["", "## Findings", "", *target_lines(rows, labels)]
    group = {label: p for p, label in labels.items()}
    for with_, without in ABLATIONS.items():
        a, b = METHODS[without].label, METHODS[with_].label
        if a in group and b in group:
            lines += ["", f"## Ablation: {b} against {a}", ""]
            lines += ablation_lines(rows, group[a], group[b], a, b)
    lines += ["", "## Every column", ""]
    head = ["scenario", "policy", *(h for _, h in COLUMNS), "train cost rate"]
    lines += markdown_table(head, ([s, labels[p], *(_ci(by[s, p], m) for m, _ in COLUMNS),
                                    _f(train_rate.get(p, float("nan")))]
                                   for s in scen for p in policies))  # fmt: skip
    return "\n".join(lines) + "\n"
