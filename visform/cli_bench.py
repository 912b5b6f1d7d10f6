"""``visform benchmark``, ``sweep``, ``learned``, ``bench`` and ``stress``: the commands that
run grids.

``visform.cli`` registers ``commands`` on its app; each grid is seeded, and benchmark and sweep
resume where an interrupted run stopped. Their options mean the same everywhere
(``visform.cli_common``): ``--seeds`` a list, ``--jobs/-j`` every core by default,
``--backend local`` by default.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from visform.cli_common import (
    DEFAULT_BACKEND,
    EXIT_FOUND,
    SEEDS_HELP,
    AddressOpt,
    BackendOpt,
    Commands,
    JobsOpt,
    ProgressOpt,
    ScenarioOpt,
    SetOpt,
    ShareKeyOpt,
    ShipCodeOpt,
    TrustOpt,
    check_out,
    fail,
    jobs_or_all,
    list_options,
    note,
    parse_seeds,
    ray_jobs,
    seeds_text,
)

commands = Commands()


@commands.command(cls=list_options("--scenarios", "--policies", "--seeds", "--sweeps"))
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
        list[str] | None,
        typer.Option(metavar="SEEDS", help=f"episode {SEEDS_HELP} (default 0..episodes-1)"),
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
    jobs: JobsOpt = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="continue the benchmark in --out (cached cells)")
    ] = False,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    progress: ProgressOpt = True,
    backend: BackendOpt = DEFAULT_BACKEND,
    address: AddressOpt = None,
    ship_code: ShipCodeOpt = False,
    share_key: ShareKeyOpt = False,
) -> None:
    """Every policy on every scenario and under camera imperfections, mean and 95% interval
    per cell: results.csv, results.md, plots and benchmark.json in --out (cells as Ray tasks
    with --backend ray)."""
    from visform.train.benchmark import BASE, BenchmarkSpec, run_benchmark

    ray_jobs(jobs, backend, address)
    n_jobs = jobs_or_all(jobs)
    seeds = parse_seeds(seeds)
    if episodes is None:
        episodes = len(seeds) if seeds else 20

    check_out(out)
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
            spec, out, n_jobs, resume, progress=progress, log=note, backend=backend,
            address=address, ship_code=ship_code, share_key=share_key,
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


@commands.command(cls=list_options("--grid", "--seeds"))
def sweep(
    grid: Annotated[
        list[str],
        typer.Option(
            help="NAME=v1,v2,...: a train.TrainConfig field or a scenario field section.field "
            "(repeatable; every combination runs)"
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("results/sweep"),
    seeds: Annotated[
        list[str] | None, typer.Option(metavar="SEEDS", help=f"training {SEEDS_HELP} (default 0)")
    ] = (None),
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
        str,
        typer.Option(
            help="local (trials one after another, in-process) or ray (a Ray Tune experiment: "
            "trials in parallel, schedulers, checkpoints; the distributed extra)"
        ),
    ] = DEFAULT_BACKEND,
    address: AddressOpt = None,
    jobs: JobsOpt = None,
    cpus: Annotated[
        int | None, typer.Option("--cpus", min=1, hidden=True, help="deprecated: --jobs")
    ] = None,
    scheduler: Annotated[
        str, typer.Option(help="with --backend ray: fifo (every trial to the end), asha or pbt")
    ] = "fifo",
    metric: Annotated[
        str, typer.Option(help="the evaluation metric the scheduler compares")
    ] = "final_formation_error",
    mode: Annotated[str, typer.Option(help="min or max: which way --metric is better")] = "min",
    reports: Annotated[
        int, typer.Option(min=1, help="evaluations and checkpoints per trial (Tune)")
    ] = 4,
    samples: Annotated[
        int | None,
        typer.Option(min=1, help="random search: this many draws of the axes (per seed)"),
    ] = None,
    search_seed: Annotated[int, typer.Option(min=0, help="the random search's seed")] = 0,
    max_concurrent: Annotated[
        int | None, typer.Option(min=1, help="trials at once (default: as CPUs allow)")
    ] = None,
    max_failures: Annotated[
        int, typer.Option(min=0, help="retries of a failed trial, from its last checkpoint")
    ] = 2,
    storage: Annotated[
        str | None,
        typer.Option(help="Tune's storage: a folder or s3://, gs://, file:// URI (default: "
                     "--out/tune)"),  # fmt: skip
    ] = None,
    ship_code: ShipCodeOpt = False,
    share_key: ShareKeyOpt = False,
    progress: ProgressOpt = True,
) -> None:
    """Train one PPO run per grid point (or random draw) and seed (this project's batched
    trainer), each trial's held-out evaluation in sweep.csv, sweep.md and sweep.png in --out
    (--backend ray: a Ray Tune experiment, resumable with --resume)."""
    from visform.train.ppo import train_config_from
    from visform.train.sweep.run import SweepSpec, run_sweep
    from visform.train.sweep.tune import TuneOptions

    if cpus is not None:  # the deprecation said on stderr, where the user reads it
        note("--cpus is deprecated: use --jobs (-j), the same setting's name on every command")
        jobs = jobs if jobs is not None else cpus
    ray_jobs(jobs, backend, address)
    if jobs is not None and backend == "local" and jobs > 1:
        fail(f"--jobs {jobs}: --backend local runs the trials one at a time; use --backend ray")
    check_out(out)
    base = train_config_from(
        None, scenario=scenario, shield=shield, timesteps=timesteps, sets=sets, hp=hp or ()
    )
    spec = SweepSpec(grid=tuple(grid), seeds=parse_seeds(seeds) or (0,), base=base,
                     samples=samples, search_seed=search_seed)  # fmt: skip
    opts = TuneOptions(
        scheduler=scheduler, metric=metric, mode=mode, reports=reports,
        max_concurrent=max_concurrent, max_failures=max_failures, storage=storage,
    )  # fmt: skip
    try:
        rows = run_sweep(
            spec, out, resume=resume, backend=backend, address=address, num_cpus=jobs,
            progress=progress, log=note, tune=opts,
            ship_code=ship_code, share_key=share_key,
        )  # fmt: skip
    except KeyboardInterrupt:
        msg = "interrupted; finished trials are kept: rerun with --resume"
        raise KeyboardInterrupt(msg) from None
    typer.echo(f"wrote {out}/sweep.md, sweep.csv and sweep.png ({len(rows)} trials)")


@commands.command(cls=list_options("--methods", "--seeds", "--scenarios"))
def learned(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path(
        "results/learned"
    ),
    runs: Annotated[Path, typer.Option(help="where the models train (one sweep per method)")] = (
        Path("runs/learned")
    ),
    methods: Annotated[
        list[str] | None,
        typer.Option(help="methods to train and compare (default: issue 14's seven)"),
    ] = None,
    seeds: Annotated[
        list[str] | None,
        typer.Option(metavar="SEEDS", help=f"training {SEEDS_HELP} (default 0..4)"),
    ] = None,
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
    jobs: JobsOpt = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="continue the benchmark in --out (cached cells)")
    ] = False,
    sets: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="override a field of every training and benchmark scenario: section.field="
            "value (repeatable; after the default initial.random=true)",
        ),
    ] = None,
    progress: ProgressOpt = True,
) -> None:
    """PPO, residual PPO (also with the velocity observation), PPO-penalty and PPO-Lagrangian
    (with and without the shield), each trained on the generalist distribution for the same
    steps and seeds (trials resumed, never retrained), benchmarked with nominal, cbf and the
    generalist: learned.md in --out, with the velocity-observation ablation."""
    from visform.train.learned import DEFAULT_METHODS, LearnedSpec, run_learned

    check_out(out)
    spec = LearnedSpec(
        methods=tuple(methods) if methods else DEFAULT_METHODS,
        seeds=parse_seeds(seeds) or (0, 1, 2, 3, 4),
        timesteps=timesteps, episodes=episodes, scenarios=tuple(scenarios or ()),
        heldout=None if heldout == "none" else heldout,
        sets=(*LearnedSpec.sets, *(sets or ())),
    )  # fmt: skip
    run_learned(spec, runs, out, jobs_or_all(jobs), resume, progress, log=note)
    typer.echo(f"wrote {out}/learned.md, learned.json and the benchmark's results")


@commands.command()
def bench(
    quick: Annotated[bool, typer.Option(help="small sizes (for tests), not the targets")] = False,
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = (
        Path("results/bench")
    ),
    readme: Annotated[
        Path | None, typer.Option(help="also regenerate this README's performance figures")
    ] = None,
    progress: ProgressOpt = True,
) -> None:
    """Speed: the QP, the envs, the peers (MPE2, VMAS) and PPO throughput, with the targets."""
    from tqdm import tqdm

    from visform.train.bench.report import readme_parts, update_readme
    from visform.train.bench.run import PHASES, BenchSpec, PeerError, run_bench

    check_out(out)
    if readme is not None:
        try:
            readme_parts(readme)  # a README without the block fails now, not after the run
        except ValueError as e:
            fail(str(e))
    bar = tqdm(total=len(PHASES), desc="bench", unit="part", disable=not progress)

    def started(phase: str) -> None:
        bar.n = PHASES.index(phase)
        bar.set_postfix_str(phase)  # refreshes

    try:
        res = run_bench(BenchSpec.make(quick), out, log=bar.write, progress=started)
        bar.n = bar.total
    except PeerError as e:  # a peer library missing or broken: the user's environment
        fail(str(e))
    finally:
        bar.close()
    if readme is not None:
        update_readme(res, readme)
    typer.echo(f"wrote {out}/bench.json" + (f" and {readme}'s figures" if readme else ""))


@commands.command(cls=list_options("--seeds", "--policies"))
def stress(
    quick: Annotated[bool, typer.Option(help="a handful of variants (seconds), for tests")] = False,
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path(
        "results/stress"
    ),
    jobs: JobsOpt = None,
    seeds: Annotated[
        list[str] | None,
        typer.Option(
            metavar="SEEDS", help=f"every run's episode {SEEDS_HELP} (default 0..1; quick 0)"
        ),
    ] = None,
    policies: Annotated[
        list[str] | None,
        typer.Option(help="nominal, random, ppo_single, ppo_triangle, chase_nearest, chase_leader "
                     "(default: all six)"),
    ] = None,
    duration: Annotated[float, typer.Option(help="longest episode of the full grid (s)")] = 15.0,
    sets: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="override a field of every variant: section.field=value (repeatable; after the "
            "variant's own overrides)",
        ),
    ] = None,
) -> None:
    """The shield's contract on a wide seeded grid of scenario variants x policies behind the
    shield: violations (must be 0), relaxed, lost and out-of-contract steps per variant, in
    stress.csv and stress.md. Exits 3 if a feasible step within the contract lost a leader."""
    from visform.train.stress.report import totals, write_outputs
    from visform.train.stress.run import POLICIES, run_stress

    if not (math.isfinite(duration) and duration > 0):
        fail(f"--duration: expected a time > 0 s, got {duration}")
    chosen = parse_seeds(seeds)
    check_out(out)
    done = []

    def progress(row: dict) -> None:
        done.append(row)
        typer.echo(
            f"[{len(done)}] {row['scenario']} {row['variant']} {row['policy']}: "
            f"violations {row['violations']}, lost {row['lost_steps']}",
            err=True,
        )

    try:
        rows = run_stress(
            quick, jobs_or_all(jobs), chosen, tuple(policies) if policies else POLICIES,
            progress=progress, duration=duration, sets=tuple(sets or ()),
        )  # fmt: skip
    except ValueError as e:
        fail(str(e))
    command = "visform stress" + (" --quick" if quick else "")
    if chosen is not None or not quick:
        command += f" --seeds {seeds_text(chosen or (0, 1))}"
    if not quick:
        command += f" --duration {duration:g}"
    command += "".join(f" --set {s}" for s in sets or ())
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
        raise typer.Exit(EXIT_FOUND)
