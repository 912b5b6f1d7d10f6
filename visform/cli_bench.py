"""``visform benchmark``, ``sweep``, ``learned``, ``bench`` and ``stress``: the commands that
run grids.

``visform.cli`` imports this module, which adds the five to its ``app``; each grid is seeded,
and benchmark and sweep resume where an interrupted run stopped.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Annotated

import typer

from visform.cli import (
    AddressOpt,
    BackendOpt,
    ProgressOpt,
    ScenarioOpt,
    SetOpt,
    TrustOpt,
    _check_out,
    _Command,
    _command,
    _fail,
    _note,
    app,
)


class _ListOptionsCommand(_Command):
    """Lets benchmark's list options take several values after one flag
    (``--policies nominal cbf``) as well as repeated flags; the next ``-...`` ends a list."""

    list_options = ("--scenarios", "--policies", "--seeds", "--sweeps")

    def make_parser(self, ctx):
        parser = super().make_parser(ctx)
        for flag in self.list_options:
            opt = getattr(parser, "_long_opt", {}).get(flag)
            if opt is None:  # pragma: no cover - click internals changed: repeat the flag
                continue

            def process(value, state, _process=opt.process):
                _process(value, state)
                while state.rargs and not state.rargs[0].startswith("-"):
                    _process(state.rargs.pop(0), state)

            opt.process = process
        return parser


@_command(cls=_ListOptionsCommand)
def benchmark(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path(
        "results/benchmark"
    ),
    scenarios: Annotated[
        list[str] | None,
        typer.Option(help="bundled names or .toml paths (default: every bundled scenario)"),
    ] = None,
    policies: Annotated[
        list[str] | None,
        typer.Option(
            help="nominal, cbf, random+shield, ppo_single[+shield], ppo_triangle[+shield], "
            "generalist[+shield], PATH/model.zip[+shield] (default: all of these that are "
            "available)"
        ),
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(help="episodes per cell (default 20, or one per --seeds)")
    ] = None,
    seeds: Annotated[
        list[int] | None, typer.Option(help="episode seeds (default 0..episodes-1)")
    ] = None,
    sweeps: Annotated[
        list[str] | None,
        typer.Option(
            help="pixel_noise, calibration, dropout, delay, leader_speed (NAME=v1,v2,... for "
            "own values) or none (default: all five)"
        ),
    ] = None,
    sweep_scenario: Annotated[str, typer.Option(help="the scenario the sweeps vary")] = (
        "paper_triangle"
    ),
    jobs: Annotated[
        int | None,
        typer.Option(
            "--jobs",
            "-j",
            help="parallel processes, or the local Ray's CPUs with --backend ray (default: all "
            "cores; 1: in-process)",
        ),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="continue the benchmark in --out (cached cells)")
    ] = False,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    progress: ProgressOpt = True,
    backend: BackendOpt = "local",
    address: AddressOpt = None,
) -> None:
    """Every policy on every scenario and under camera imperfections, mean and 95% interval
    per cell: results.csv, results.md, plots and benchmark.json in --out (cells as Ray tasks
    with --backend ray)."""
    from train.benchmark import BASE, BenchmarkSpec, run_benchmark

    n_jobs = jobs if jobs is not None else (os.cpu_count() or 1)
    if n_jobs < 1:
        _fail(f"--jobs: expected >= 1, got {n_jobs}")
    if episodes is None:
        episodes = len(seeds) if seeds else 20

    _check_out(out)
    spec = BenchmarkSpec(
        scenarios=tuple(scenarios) if scenarios else None,
        policies=tuple(policies) if policies else None,
        episodes=episodes,
        seeds=tuple(seeds) if seeds else None,
        sweeps=tuple(sweeps) if sweeps else None,
        sweep_scenario=sweep_scenario,
        sets=tuple(sets or ()),
        trust_models=trust_model,
    )
    try:
        rows = run_benchmark(
            spec, out, n_jobs, resume, progress=progress, log=_note, backend=backend,
            address=address,
        )  # fmt: skip
    except KeyboardInterrupt:
        msg = "interrupted; finished cells are cached: rerun with --resume"
        raise KeyboardInterrupt(msg) from None
    head = ("scenario", "policy", "violations", "final err", "interv.")
    typer.echo(f"{head[0]:<20} {head[1]:<22} {head[2]:>10} {head[3]:>10} {head[4]:>8}")
    for r in rows:
        if r["sweep"] == BASE:
            typer.echo(
                f"{r['scenario']:<20} {r['policy']:<22} {r['violation_fraction_mean']:>10.4f} "
                f"{r['final_formation_error_mean']:>10.4f} {r['intervention_rate_mean']:>8.3f}"
            )
    typer.echo(f"wrote {out}/results.md, results.csv, benchmark.json and plots ({len(rows)} cells)")


class _SweepCommand(_ListOptionsCommand):
    list_options = ("--grid", "--seeds")


@_command(cls=_SweepCommand)
def sweep(
    grid: Annotated[
        list[str],
        typer.Option(
            help="NAME=v1,v2,...: a train.TrainConfig field or a scenario field section.field "
            "(repeatable; every combination runs)"
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("results/sweep"),
    seeds: Annotated[list[int] | None, typer.Option(help="training seeds (default 0)")] = None,
    scenario: ScenarioOpt = "paper_single",
    shield: Annotated[bool, typer.Option("--shield/--no-shield", help="CBF in the loop")] = True,
    timesteps: Annotated[int | None, typer.Option(help="environment steps per trial")] = None,
    sets: SetOpt = None,
    hp: Annotated[
        list[str] | None,
        typer.Option("--hp", help="a TrainConfig field for every trial: name=value"),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="continue the sweep in --out (finished trials)")
    ] = False,
    backend: Annotated[
        str, typer.Option(help="ray (Ray tasks; the distributed extra) or local (in-process)")
    ] = "ray",
    address: AddressOpt = None,
    cpus: Annotated[
        int | None, typer.Option(help="CPUs of the local Ray (default: all); not with --address")
    ] = None,
    progress: ProgressOpt = True,
) -> None:
    """Train one PPO run per grid point and seed (this project's batched trainer), each
    trial's held-out evaluation in sweep.csv, sweep.md and sweep.png in --out."""
    from train.ppo import train_config_from
    from train.sweep.run import SweepSpec, run_sweep

    if cpus is not None and cpus < 1:
        _fail(f"--cpus: expected >= 1, got {cpus}")
    _check_out(out)
    base = train_config_from(
        None, scenario=scenario, shield=shield, timesteps=timesteps, sets=sets, hp=hp or ()
    )
    spec = SweepSpec(grid=tuple(grid), seeds=tuple(seeds) if seeds else (0,), base=base)
    try:
        rows = run_sweep(
            spec, out, resume=resume, backend=backend, address=address, num_cpus=cpus,
            progress=progress, log=_note,
        )  # fmt: skip
    except KeyboardInterrupt:
        msg = "interrupted; finished trials are kept: rerun with --resume"
        raise KeyboardInterrupt(msg) from None
    typer.echo(f"wrote {out}/sweep.md, sweep.csv and sweep.png ({len(rows)} trials)")


class _LearnedCommand(_ListOptionsCommand):
    list_options = ("--methods", "--seeds", "--scenarios")


@_command(cls=_LearnedCommand)
def learned(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path(
        "results/learned"
    ),
    runs: Annotated[Path, typer.Option(help="where the models train (one sweep per method)")] = (
        Path("runs/learned")
    ),
    methods: Annotated[
        list[str] | None, typer.Option(help="methods to train and compare (default: all seven)")
    ] = None,
    seeds: Annotated[list[int] | None, typer.Option(help="training seeds (default 0..4)")] = None,
    timesteps: Annotated[int, typer.Option(help="environment steps per method and seed")] = (
        300_000
    ),
    episodes: Annotated[
        int, typer.Option(help="episodes per cell, split evenly among the seeds")
    ] = 20,
    scenarios: Annotated[
        list[str] | None, typer.Option(help="scenarios (default: every bundled one)")
    ] = None,
    heldout: Annotated[
        str, typer.Option(help="folder of held-out formations (*.toml); 'none' for none")
    ] = "docs/heldout",
    jobs: Annotated[int, typer.Option(help="benchmark worker processes")] = 1,
    resume: Annotated[
        bool, typer.Option("--resume", help="continue the benchmark in --out (cached cells)")
    ] = False,
    progress: ProgressOpt = True,
) -> None:
    """PPO, residual PPO (also with the velocity observation), PPO-penalty and PPO-Lagrangian
    (with and without the shield), each trained on the generalist distribution for the same
    steps and seeds (trials resumed, never retrained), benchmarked with nominal, cbf and the
    generalist: learned.md in --out, with the velocity-observation ablation."""
    from train.learned import METHODS, LearnedSpec, run_learned

    if jobs < 1:
        _fail(f"--jobs: expected >= 1, got {jobs}")
    _check_out(out)
    spec = LearnedSpec(
        methods=tuple(methods) if methods else tuple(METHODS),
        seeds=tuple(seeds) if seeds else (0, 1, 2, 3, 4),
        timesteps=timesteps, episodes=episodes, scenarios=tuple(scenarios or ()),
        heldout=None if heldout == "none" else heldout,
    )  # fmt: skip
    run_learned(spec, runs, out, jobs, resume, progress, log=_note)
    typer.echo(f"wrote {out}/learned.md, learned.json and the benchmark's results")


@_command()
def bench(
    quick: Annotated[bool, typer.Option(help="small sizes (for tests), not the targets")] = False,
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = (
        Path("results/bench")
    ),
    readme: Annotated[
        Path | None, typer.Option(help="also regenerate this README's performance figures")
    ] = None,
) -> None:
    """Speed: the QP, the envs, the peers (MPE2, VMAS) and PPO throughput, with the targets."""
    from train.bench.report import readme_parts, update_readme
    from train.bench.run import BenchSpec, PeerError, run_bench

    _check_out(out)
    if readme is not None:
        try:
            readme_parts(readme)  # a README without the block fails now, not after the run
        except ValueError as e:
            _fail(str(e))
    try:
        res = run_bench(BenchSpec.make(quick), out, log=typer.echo)
    except PeerError as e:  # a peer library missing or broken: the user's environment
        _fail(str(e))
    if readme is not None:
        update_readme(res, readme)
    typer.echo(f"wrote {out}/bench.json" + (f" and {readme}'s figures" if readme else ""))


@app.command()
def stress(
    quick: Annotated[bool, typer.Option(help="a handful of variants (seconds), for tests")] = False,
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path(
        "results/stress"
    ),
    jobs: Annotated[int, typer.Option("--jobs", "-j", help="parallel processes")] = 1,
    seeds: Annotated[
        int | None, typer.Option(help="episodes per variant and policy (default 2; quick 1)")
    ] = None,
    policies: Annotated[
        list[str] | None,
        typer.Option(help="nominal, random, ppo_single, ppo_triangle (default: all four)"),
    ] = None,
    duration: Annotated[float, typer.Option(help="longest episode of the full grid (s)")] = 15.0,
) -> None:
    """The shield's contract on a wide seeded grid of scenario variants x policies behind the
    shield: violations (must be 0), relaxed, lost and out-of-contract steps per variant, in
    stress.csv and stress.md. Exits 1 if a feasible step within the contract lost a leader."""
    from train.stress.report import totals, write_outputs
    from train.stress.run import POLICIES, run_stress

    if jobs < 1:
        _fail(f"--jobs: expected >= 1, got {jobs}")
    if not (math.isfinite(duration) and duration > 0):
        _fail(f"--duration: expected a time > 0 s, got {duration}")
    try:
        done = []

        def progress(row: dict) -> None:
            done.append(row)
            typer.echo(
                f"[{len(done)}] {row['scenario']} {row['variant']} {row['policy']}: "
                f"violations {row['violations']}, lost {row['lost_steps']}",
                err=True,
            )

        rows = run_stress(
            quick,
            jobs,
            seeds,
            tuple(policies) if policies else POLICIES,
            progress=progress,
            duration=duration,
        )
    except ValueError as e:
        _fail(str(e))
    command = "visform stress" + (" --quick" if quick else "")
    if not quick:
        command += f" --seeds {seeds or 2} --duration {duration:g}"
        command += f" --jobs {jobs}" if jobs > 1 else ""
    command += f" --out {out}"
    write_outputs(rows, out, command)
    t = totals(rows)
    typer.echo(
        f"{t['runs']} runs, {t['follower_steps']} follower-steps ({t['steps_in_contract']} "
        f"within the contract): violations {t['violations']}, relaxed {t['relaxed_steps']}, "
        f"lost {t['lost_steps']}, out of contract {t['assumption_violated_steps']}"
    )
    typer.echo(f"wrote {out}/stress.md and stress.csv")
    if t["violations"]:
        raise typer.Exit(1)
