"""The ``visform`` command line. Every ``--set section.field=value`` maps onto the scenario's
frozen dataclasses (``visform_env.config``), exactly as TOML files and Python keywords do."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="visform: vision-based formation control under camera FOV limits, with a CBF shield.",
    pretty_exceptions_enable=False,
)

ScenarioOpt = Annotated[str, typer.Option("--scenario", "-s", help="bundled name or .toml path")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="override a scenario field: section.field=value (repeatable)"),
]
SeedOpt = Annotated[int, typer.Option("--seed", help="episode seed")]
POLICY_HELP = "nominal, cbf, random, zero, ppo_single, ppo_triangle or PATH/model.zip (+shield)"
TrustOpt = Annotated[
    bool,
    typer.Option(
        "--trust-model",
        help="load a model not verified as shipped or trained here (its pickles can run code)",
    ),
]


def _fail(msg: str) -> None:
    typer.secho(f"error: {msg}", err=True, fg="red")
    raise typer.Exit(2)


def _policy(policy: str, shield: bool, seed: int, trust: bool = False):
    """``train.registry.resolve_policy``, its errors as a CLI error."""
    from train.registry import resolve_policy

    try:
        return resolve_policy(policy, shield, seed, trust)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))


def _config(scenario: str, sets: list[str] | None):
    from visform_env.config import ConfigError, load_scenario

    try:
        return load_scenario(scenario, sets or ())
    except ConfigError as e:
        _fail(str(e))


@app.command()
def scenarios() -> None:
    """List the bundled scenarios, one line each."""
    from visform_env.config import list_scenarios, load_scenario

    for name, desc in list_scenarios().items():
        cfg = load_scenario(name)
        n = len(cfg.formation_graph.names)
        typer.echo(f"{name:<20} {n:>2} robots  {desc}")


@app.command()
def check(
    scenario: Annotated[str, typer.Argument(help="bundled name or .toml path")],
    seeds: Annotated[
        int, typer.Option("--seeds", help="seeds of the shielded rollouts (0..N-1)", min=1)
    ] = 3,
) -> None:
    """Check a scenario: PettingZoo's and Gymnasium's API tests, a seeded determinism check
    and shielded rollouts; prints each result and exits 2 if any failed."""
    from visform.check import check_scenario

    report = check_scenario(scenario, seeds=range(seeds), raise_on_failure=False)
    typer.echo(report.format())
    if not report.ok:
        raise typer.Exit(2)


@app.command()
def render(
    scenario: ScenarioOpt = "paper_triangle",
    out: Annotated[Path, typer.Option("--out", "-o", help="output .gif")] = Path("episode.gif"),
    policy: Annotated[str, typer.Option(help=POLICY_HELP)] = "random",
    shield: Annotated[bool, typer.Option("--shield/--no-shield")] = False,
    seed: SeedOpt = 0,
    steps: Annotated[int, typer.Option(help="steps to render (0: whole episode)")] = 0,
    every: Annotated[int, typer.Option(help="render every n-th step")] = 2,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
) -> None:
    """Write an animation (GIF) of one episode (the whole episode unless --steps), random
    actions by default. The world view's limits are fixed over the whole animation."""
    import copy

    import numpy as np
    from tqdm import tqdm

    from safety.shield import SafetyShield
    from visform_env.parallel import FormationEnv
    from visform_env.rendering import Renderer, save_gif

    if out.suffix.lower() != ".gif":
        _fail(f"--out must end in .gif, got {str(out)!r}")
    if every < 1 or steps < 0:
        _fail("--every must be >= 1 and --steps >= 0")
    cfg = _config(scenario, sets)
    factory, shielded, _ = _policy(policy, shield, seed, trust_model)
    env = FormationEnv(cfg)
    if shielded:
        env = SafetyShield(env)
    pol = factory(env)
    obs, _ = env.reset(seed=seed)
    pol.reset(seed=seed)
    base = env.unwrapped
    # the episode first, the frames after: the view is fixed to a box around every pose of
    # the episode, which is known only at its end
    trail = [base.state_.poses[0].copy()]
    shots = [(copy.deepcopy(base.state_), 1)]
    k = 0
    total = steps or base.max_cycles
    with tqdm(total=total, desc=f"render {cfg.name}", unit="step") as bar:
        while env.agents and (not steps or k < steps):
            obs, *_ = env.step(pol.act(obs))
            k += 1
            trail.append(base.state_.poses[0].copy())
            bar.update()
            if k % every == 0:
                shots.append((copy.deepcopy(base.state_), len(trail)))
    env.close()
    poses = np.asarray(trail)
    renderer = Renderer(base.core)
    renderer.fix_view(poses[..., :2])
    frames = [renderer.draw(state, poses[:n]) for state, n in shots]
    renderer.close()
    fps = max(1, round(base.metadata["render_fps"] / every))
    save_gif(frames, out, fps=fps)
    typer.echo(f"wrote {out} ({len(frames)} frames over {k * cfg.episode.dt:g} s, {fps} fps)")


@app.command()
def run(
    scenario: ScenarioOpt = "paper_single",
    policy: Annotated[str, typer.Option(help=POLICY_HELP)] = "cbf",
    shield: Annotated[bool, typer.Option("--shield/--no-shield", help="filter the policy")] = False,
    seed: SeedOpt = 0,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("results/run"),
    animate: Annotated[bool, typer.Option(help="also write episode.gif")] = False,
) -> None:
    """One episode: metrics.json, timeseries.csv and plots in --out."""
    from baselines.rollout import HEADLINE_METRICS, episode_metrics, rollout, write_timeseries
    from visform_env.io import write_json
    from visform_env.plots import plot_barrier, plot_formation_error, plot_trajectory

    cfg = _config(scenario, sets)
    factory, shielded, label = _policy(policy, shield, seed, trust_model)
    from tqdm import tqdm

    with tqdm(total=cfg.episode.steps, desc=f"{label} on {cfg.name}", unit="step") as bar:
        rec = rollout(cfg, factory, [seed], shield=shielded, progress=lambda k: bar.update(1))
    m = episode_metrics(rec)
    m.update({"scenario": cfg.name, "policy": label, "seed": seed, "shield": shielded})
    write_json(out / "metrics.json", m)
    write_json(out / "config.json", cfg.to_dict())
    write_timeseries(rec, out / "timeseries.csv")
    snaps = tuple(float(t) for t in range(0, int(cfg.episode.duration) + 1, 5))
    plot_trajectory(rec, out / "trajectory.png", snapshots=snaps[:5])
    plot_barrier(rec, out / "barrier.png")
    plot_formation_error(rec, out / "formation_error.png")
    if animate:
        render(
            scenario=scenario,
            out=out / "episode.gif",
            policy=policy,
            shield=shield,
            seed=seed,
            steps=0,
            every=2,
            sets=sets,
        )
    from safety.barrier import describe_barrier

    for key in HEADLINE_METRICS:
        if key == "min_barrier":
            typer.echo(f"{key:<24} {describe_barrier(m[key], 6)}")
            continue
        typer.echo(
            f"{key:<24} {m[key]:.6g}" if isinstance(m[key], float) else f"{key:<24} {m[key]}"
        )
    typer.echo(f"wrote {out}/")


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path(
        "results/reproduction"
    ),
) -> None:
    """Regenerate the paper's Figs. 2-6 and REPRODUCTION.md."""
    from tqdm import tqdm

    from baselines.reproduce import reproduce as run_reproduce
    from safety.barrier import describe_barrier

    bar = tqdm(total=1, desc="reproduce", unit="run")

    def progress(name: str, i: int, n: int) -> None:
        bar.total = n + 1  # the runs, then the figures
        bar.set_postfix_str(name)
        bar.n = i
        bar.refresh()

    metrics = run_reproduce(out, progress)
    bar.n = bar.total
    bar.refresh()
    bar.close()
    for name, m in metrics.items():
        typer.echo(
            f"{name:<28} min h {describe_barrier(m['min_barrier']):>9}   final error "
            f"{m['final_formation_error']:.3f} m"
        )
    typer.echo(f"wrote {out}/REPRODUCTION.md and figures")


@app.command()
def train(
    scenario: ScenarioOpt = "paper_single",
    shield: Annotated[bool, typer.Option("--shield/--no-shield", help="CBF in the loop")] = True,
    timesteps: Annotated[int | None, typer.Option(help="total environment steps")] = None,
    seed: SeedOpt = 0,
    out: Annotated[Path, typer.Option("--out", "-o", help="run folder")] = Path("runs/ppo"),
    resume: Annotated[Path | None, typer.Option(help="continue the run in this folder")] = None,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    hp: Annotated[
        list[str] | None,
        typer.Option("--hp", help="a train.TrainConfig field: name=value (repeatable)"),
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Train PPO (stable-baselines3), one policy shared by all followers."""
    from train.ppo import train_config_from, train_run

    folder = resume or out
    try:
        if resume is not None:
            cfg = train_config_from(resume / "config.json", timesteps=timesteps)
        else:
            cfg = train_config_from(
                None,
                scenario=scenario,
                shield=shield,
                timesteps=timesteps,
                seed=seed,
                sets=sets,
                hp=hp or (),
            )
        _config(cfg.scenario, list(cfg.sets))  # scenario errors before any work starts
        summary = train_run(cfg, folder, resume=resume is not None, progress_bar=progress,
                            trust=trust_model)  # fmt: skip
    except KeyboardInterrupt as e:
        typer.secho(str(e) or "interrupted", err=True, fg="yellow")
        raise typer.Exit(130) from None
    except ValueError as e:
        _fail(str(e))
    fe = summary["final_eval"]
    typer.echo(
        f"trained {summary['num_timesteps']} steps in {summary['wall_time_s']:.0f} s "
        f"({summary['steps_per_second']:.0f} steps/s); train violations "
        f"{summary['train_violations']}; eval final error {fe['final_formation_error']:.3f} m, "
        f"min h {fe['min_barrier']:.3f}"
    )
    typer.echo(f"wrote {folder}/model.zip")


@app.command()
def evaluate(
    policy: Annotated[str, typer.Option(help=POLICY_HELP)],
    scenario: ScenarioOpt = "paper_single",
    shield: Annotated[bool, typer.Option("--shield/--no-shield")] = False,
    episodes: Annotated[int, typer.Option(help="episodes (seeds seed, seed+1, ...)")] = 20,
    seed: Annotated[int, typer.Option(help="first seed")] = 10_000,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="write metrics.json")] = None,
) -> None:
    """Metrics over many episodes: mean and 95% interval."""
    from baselines.rollout import episode_metrics, rollout
    from train.stats import aggregate
    from visform_env.io import write_json

    if episodes < 1:
        _fail(f"--episodes: expected >= 1, got {episodes}")
    cfg = _config(scenario, sets)
    factory, shielded, label = _policy(policy, shield, seed, trust_model)
    seeds = list(range(seed, seed + episodes))
    from tqdm import tqdm

    desc = f"{label} on {cfg.name}, {episodes} episodes"
    with tqdm(total=cfg.episode.steps, desc=desc, unit="step") as bar:
        rec = rollout(cfg, factory, seeds, shield=shielded, progress=lambda k: bar.update(1))
    per = [episode_metrics(rec, b) for b in range(episodes)]
    agg = aggregate(per)
    for key in (
        "final_formation_error",
        "rms_formation_error",
        "min_barrier",
        "violation_fraction",
        "time_to_formation",
        "return",
        "intervention_rate",
        "infeasible_steps",
    ):
        a = agg[key]
        typer.echo(f"{key:<24} {a['mean']:>10.4g}  [{a['ci_low']:.4g}, {a['ci_high']:.4g}]")
    if out is not None:
        write_json(
            out / "metrics.json",
            {
                "scenario": cfg.name,
                "policy": label,
                "shield": shielded,
                "seeds": seeds,
                "aggregate": agg,
                "episodes": per,
            },
        )
        typer.echo(f"wrote {out}/metrics.json")


class _ListOptionsCommand(typer.core.TyperCommand):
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


@app.command(cls=_ListOptionsCommand)
def benchmark(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")],
    scenarios: Annotated[
        list[str] | None,
        typer.Option(help="bundled names or .toml paths (default: every bundled scenario)"),
    ] = None,
    policies: Annotated[
        list[str] | None,
        typer.Option(
            help="nominal, cbf, random+shield, ppo_single[+shield], ppo_triangle[+shield], "
            "PATH/model.zip[+shield] (default: all of these that are available)"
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
        typer.Option("--jobs", "-j", help="parallel processes (default: all cores; 1: in-process)"),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="continue the benchmark in --out (cached cells)")
    ] = False,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Every policy on every scenario and under camera imperfections, mean and 95% interval
    per cell: results.csv, results.md, plots and benchmark.json in --out."""
    import os

    from train.benchmark import BASE, BenchmarkSpec, WorkerError, run_benchmark

    n_jobs = jobs if jobs is not None else (os.cpu_count() or 1)
    if n_jobs < 1:
        _fail(f"--jobs: expected >= 1, got {n_jobs}")
    if episodes is None:
        episodes = len(seeds) if seeds else 20

    def note(msg: str) -> None:
        typer.secho(f"note: {msg}", err=True, fg="yellow")

    try:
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
        rows = run_benchmark(spec, out, n_jobs, resume, progress=progress, log=note)
    except KeyboardInterrupt:
        typer.secho(
            "interrupted; finished cells are cached: rerun with --resume", err=True, fg="yellow"
        )
        raise typer.Exit(130) from None
    except (ValueError, WorkerError) as e:
        _fail(str(e))
    head = ("scenario", "policy", "violations", "final err", "interv.")
    typer.echo(f"{head[0]:<20} {head[1]:<22} {head[2]:>10} {head[3]:>10} {head[4]:>8}")
    for r in rows:
        if r["sweep"] == BASE:
            typer.echo(
                f"{r['scenario']:<20} {r['policy']:<22} {r['violation_fraction_mean']:>10.4f} "
                f"{r['final_formation_error_mean']:>10.4f} {r['intervention_rate_mean']:>8.3f}"
            )
    typer.echo(f"wrote {out}/results.md, results.csv, benchmark.json and plots ({len(rows)} cells)")


@app.command()
def bench(
    quick: Annotated[bool, typer.Option(help="small sizes (for tests), not the targets")] = False,
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("results/bench"),
    readme: Annotated[
        Path | None, typer.Option(help="also regenerate this README's performance figures")
    ] = None,
) -> None:
    """Speed: the QP, the envs, the peers (MPE2, VMAS) and PPO throughput, with the targets."""
    from train.bench import BenchSpec, PeerError, run_bench, update_readme

    try:
        res = run_bench(BenchSpec.make(quick), out, log=typer.echo)
        if readme is not None:
            update_readme(res, readme)
    except (PeerError, ValueError) as e:
        _fail(str(e))
    typer.echo(f"wrote {out}/bench.json" + (f" and {readme}'s figures" if readme else ""))


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover
        typer.secho("interrupted", err=True, fg="yellow")
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
