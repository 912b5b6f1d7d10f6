"""The ``visform`` command line. Every ``--set section.field=value`` maps onto the scenario's
frozen dataclasses (``visform_env.config``), exactly as TOML files and Python keywords do.

Conventions shared by every command: the default scenario is ``DEFAULT_SCENARIO``; output goes
to ``results/<command>`` unless ``--out`` says otherwise, and ``--out`` is checked (a folder,
writable, space left) before any work; long work shows a progress bar (``--progress/
--no-progress``). A user's mistake (a bad value, file or folder) ends in one ``error:`` line on
stderr and exit status 2; anything else is a bug, reported in one line with exit status 1, its
traceback shown with ``visform --debug ...``.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
from pathlib import Path
from typing import Annotated

import typer

from train.ppo import MAX_SEED, TrainConfig

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="visform: vision-based formation control under camera FOV limits, with a CBF shield.",
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # usage errors as plain lines ("Error: ..."), not a drawn box
)

#: The scenario every command runs when ``--scenario`` is not given.
DEFAULT_SCENARIO = "paper_single"
#: Free space an output folder must have before a command starts (MB): the largest output of
#: one command (a training run's checkpoints and logs) is a few MB; this leaves a wide margin.
MIN_FREE_MB = 64

ScenarioOpt = Annotated[str, typer.Option("--scenario", "-s", help="bundled name or .toml path")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="override a scenario field: section.field=value (repeatable)"),
]
SeedOpt = Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="episode seed")]
ProgressOpt = Annotated[
    bool, typer.Option("--progress/--no-progress", help="show a progress bar on stderr")
]
BackendOpt = Annotated[
    str,
    typer.Option(help="local (processes here) or ray (Ray tasks: the distributed extra)"),
]
AddressOpt = Annotated[
    str | None,
    typer.Option(help="the Ray cluster's head, HOST:PORT or auto (default: a local Ray)"),
]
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


def _note(msg: str) -> None:
    typer.secho(f"note: {msg}", err=True, fg="yellow")


#: What a user's mistake raises: the project's own errors (``ConfigError``, ``BenchmarkError``,
#: ``ModelError``, ... are ``ValueError``s), bad files and folders (``OSError``) and a worker of
#: the benchmark (or a Ray task's, too often) that died (its message says what to do).
def _user_errors() -> tuple[type[BaseException], ...]:
    from train.benchmark.run import WorkerError
    from train.distributed import WorkerLost

    return (ValueError, OSError, WorkerError, WorkerLost)


def _message(e: BaseException) -> str:
    if isinstance(e, OSError) and e.strerror:
        where = f": {e.filename!s}" if e.filename else ""
        return f"{e.strerror}{where}"
    return str(e) or type(e).__name__


def _debug(ctx: typer.Context) -> bool:
    return bool((ctx.find_root().obj or {}).get("debug")) or bool(os.environ.get("VISFORM_DEBUG"))


class _Command(typer.core.TyperCommand):
    """Every command runs through ``invoke``: user mistakes become one ``error:`` line and
    exit 2, an interrupt exit 130, a bug one line and exit 1 (``--debug``: the traceback)."""

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except (typer.Exit, typer.Abort):
            raise
        except KeyboardInterrupt as e:
            typer.secho(str(e) or "interrupted", err=True, fg="yellow")
            raise typer.Exit(130) from None
        except Exception as e:
            if _debug(ctx) or type(e).__module__.startswith("typer"):  # typer's usage errors
                raise
            if isinstance(e, _user_errors()):
                _fail(_message(e))
            typer.secho(
                f"error: internal error ({type(e).__name__}: {e}); this is a bug, please "
                "report it with the traceback from `visform --debug ...`",
                err=True,
                fg="red",
            )
            raise typer.Exit(1) from None


def _version(value: bool) -> None:
    if value:
        from visform._version import __version__

        typer.echo(f"visform {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="print the version and exit"
        ),
    ] = False,
    debug: Annotated[
        bool,
        typer.Option(
            "--debug", help="show the full traceback of any error (also: VISFORM_DEBUG=1)"
        ),
    ] = False,
) -> None:
    """visform: vision-based formation control under camera FOV limits, with a CBF shield."""
    ctx.obj = {"debug": debug}


def _command(**kwargs):
    kwargs.setdefault("cls", _Command)
    return app.command(**kwargs)


def _check_out(out: Path, kind: str = "folder") -> None:
    """Refuse an ``--out`` that cannot be written, before any work: a file where a folder is
    expected (or the reverse), a folder without write permission, a disk nearly full."""
    out = Path(out)
    if kind == "folder" and out.exists() and not out.is_dir():
        _fail(f"--out {str(out)!r} is a file, expected a folder")
    if kind == "file" and out.is_dir():
        _fail(f"--out {str(out)!r} is a folder, expected a file name")
    parent = out if kind == "folder" else out.parent
    existing = parent
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        _fail(f"--out {str(out)!r}: {str(existing)!r} is a file, so no folder can be made there")
    if not os.access(existing, os.W_OK | os.X_OK):
        _fail(f"--out {str(out)!r}: {str(existing)!r} is not writable")
    try:
        free = shutil.disk_usage(existing).free
    except OSError:  # the free space cannot be known here: the write itself will tell
        return
    if free < MIN_FREE_MB * 2**20:
        _fail(
            f"--out {str(out)!r}: only {free / 2**20:.1f} MB free on its disk, need at least "
            f"{MIN_FREE_MB} MB"
        )


def _policy(policy: str, shield: bool, seed: int, trust: bool = False):
    """``train.registry.resolve_policy``, its errors as a CLI error."""
    from train.registry import resolve_policy

    try:
        return resolve_policy(policy, shield, seed, trust)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))


def _config(scenario: str, sets: list[str] | None):
    from visform_env.config import load_scenario

    return load_scenario(scenario, sets or ())


@_command()
def scenarios() -> None:
    """List the bundled scenarios, one line each."""
    from visform_env.config import list_scenarios, load_scenario

    for name, desc in list_scenarios().items():
        cfg = load_scenario(name)
        n = len(cfg.formation_graph.names)
        typer.echo(f"{name:<20} {n:>2} robots  {desc}")


@_command()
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


@_command()
def render(
    scenario: ScenarioOpt = DEFAULT_SCENARIO,
    out: Annotated[Path, typer.Option("--out", "-o", help="output .gif")] = Path(
        "results/render/episode.gif"
    ),
    policy: Annotated[str, typer.Option(help=POLICY_HELP)] = "random",
    shield: Annotated[bool, typer.Option("--shield/--no-shield")] = False,
    seed: SeedOpt = 0,
    steps: Annotated[int, typer.Option(help="steps to render (0: whole episode)")] = 0,
    every: Annotated[int, typer.Option(help="render every n-th step")] = 2,
    sets: SetOpt = None,
    progress: ProgressOpt = True,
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
    _check_out(out, "file")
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
    with tqdm(total=total, desc=f"render {cfg.name}", unit="step", disable=not progress) as bar:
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


@_command()
def run(
    scenario: ScenarioOpt = DEFAULT_SCENARIO,
    policy: Annotated[str, typer.Option(help=POLICY_HELP)] = "cbf",
    shield: Annotated[bool, typer.Option("--shield/--no-shield", help="filter the policy")] = False,
    seed: SeedOpt = 0,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("results/run"),
    animate: Annotated[bool, typer.Option(help="also write episode.gif")] = False,
    progress: ProgressOpt = True,
) -> None:
    """One episode: metrics.json, timeseries.csv and plots in --out."""
    from baselines.rollout import HEADLINE_METRICS, episode_metrics, rollout, write_timeseries
    from visform_env.io import write_json
    from visform_env.plots import plot_barrier, plot_formation_error, plot_trajectory

    cfg = _config(scenario, sets)
    factory, shielded, label = _policy(policy, shield, seed, trust_model)
    _check_out(out)
    from tqdm import tqdm

    desc = f"{label} on {cfg.name}"
    with tqdm(total=cfg.episode.steps, desc=desc, unit="step", disable=not progress) as bar:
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
            progress=progress,
            trust_model=trust_model,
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


@_command()
def reproduce(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path(
        "results/reproduce"
    ),
    progress: ProgressOpt = True,
) -> None:
    """Regenerate the paper's Figs. 2-6 and REPRODUCTION.md."""
    from tqdm import tqdm

    from baselines.reproduce import reproduce as run_reproduce
    from safety.barrier import describe_barrier

    _check_out(out)
    bar = tqdm(total=1, desc="reproduce", unit="run", disable=not progress)

    def report(name: str, i: int, n: int) -> None:
        bar.total = n + 1  # the runs, then the figures
        bar.set_postfix_str(name)
        bar.n = i
        bar.refresh()

    metrics = run_reproduce(out, report)
    bar.n = bar.total
    bar.refresh()
    bar.close()
    for name, m in metrics.items():
        typer.echo(
            f"{name:<28} min h {describe_barrier(m['min_barrier']):>9}   final error "
            f"{m['final_formation_error']:.3f} m"
        )
    typer.echo(f"wrote {out}/REPRODUCTION.md and figures")


#: ``train`` options a saved run fixes: with ``--resume`` they must be left out or agree.
_RUN_FIXED = {"scenario": "scenario", "shield": "shield", "seed": "seed"}


def _explicit(ctx: typer.Context, name: str) -> bool:
    """Whether the user gave option ``name`` (not its default)."""
    src = ctx.get_parameter_source(name)
    return src is not None and src.name != "DEFAULT"


def _check_resume(ctx: typer.Context, saved, out: Path, resume: Path, sets, hp) -> None:
    """Refuse ``train --resume`` options that contradict the saved run (they were ignored)."""
    wrong = []
    for opt, field in _RUN_FIXED.items():
        new = ctx.params[opt]
        if _explicit(ctx, opt) and new != getattr(saved, field):
            wrong.append(f"--{opt} {new!r} (the run has {getattr(saved, field)!r})")
    if sets:
        wrong.append(f"--set {' '.join(sets)} (the run has {list(saved.sets)})")
    for item in hp or ():
        name = item.partition("=")[0].strip()
        wrong.append(f"--hp {item} (the run has {name}={getattr(saved, name, '?')!r})")
    if _explicit(ctx, "out") and Path(out).resolve() != Path(resume).resolve():
        wrong.append(f"--out {str(out)!r} (--resume continues in {str(resume)!r})")
    if wrong:
        _fail(
            f"--resume {str(resume)!r} continues the saved run as it was configured; these "
            f"options contradict it: {'; '.join(wrong)}. Drop them (only --timesteps may "
            "change, to extend the run), or start a new run with another --out"
        )


@_command()
def train(
    ctx: typer.Context,
    scenario: ScenarioOpt = TrainConfig.scenario,
    shield: Annotated[bool, typer.Option("--shield/--no-shield", help="CBF in the loop")] = True,
    timesteps: Annotated[
        int | None,
        typer.Option(
            min=1,
            help=f"total environment steps (default {TrainConfig.timesteps:,}; with --resume: "
            "the saved run's, or a larger total to extend it)",
        ),
    ] = None,
    seed: SeedOpt = TrainConfig.seed,
    out: Annotated[Path, typer.Option("--out", "-o", help="run folder")] = Path("results/train"),
    resume: Annotated[
        Path | None,
        typer.Option(help="continue the run in this folder (its saved options; no others)"),
    ] = None,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    hp: Annotated[
        list[str] | None,
        typer.Option("--hp", help="a train.TrainConfig field: name=value (repeatable)"),
    ] = None,
    progress: ProgressOpt = True,
) -> None:
    """Train PPO (stable-baselines3), one policy shared by all followers."""
    from train.ppo import train_config_from, train_run

    folder = resume or out
    if resume is not None:
        cfg = train_config_from(resume / "config.json", timesteps=timesteps)
        _check_resume(ctx, cfg, out, resume, sets, hp)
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
        if timesteps is None and not any(h.split("=")[0].strip() == "timesteps" for h in hp or ()):
            _note(f"--timesteps not given: training the default {cfg.timesteps:,} steps")
    cfg.scenario_config()  # scenario (or distribution) errors before any work starts
    _check_out(folder)
    summary = train_run(
        cfg, folder, resume=resume is not None, progress_bar=progress, trust=trust_model
    )
    fe = summary["final_eval"]
    typer.echo(
        f"trained {summary['num_timesteps']} steps in {summary['wall_time_s']:.0f} s "
        f"({summary['steps_per_second']:.0f} steps/s); train violations "
        f"{summary['train_violations']}; eval final error {fe['final_formation_error']:.3f} m, "
        f"min h {fe['min_barrier']:.3f}"
    )
    typer.echo(f"wrote {folder}/model.zip")


@_command()
def evaluate(
    policy: Annotated[str, typer.Option(help=POLICY_HELP)],
    scenario: ScenarioOpt = DEFAULT_SCENARIO,
    shield: Annotated[bool, typer.Option("--shield/--no-shield")] = False,
    episodes: Annotated[int, typer.Option(help="episodes (seeds seed, seed+1, ...)")] = 20,
    seed: Annotated[int, typer.Option(min=0, max=MAX_SEED, help="first seed")] = 10_000,
    sets: SetOpt = None,
    trust_model: TrustOpt = False,
    out: Annotated[Path, typer.Option("--out", "-o", help="folder for metrics.json")] = Path(
        "results/evaluate"
    ),
    progress: ProgressOpt = True,
) -> None:
    """Metrics over many episodes: mean and 95% interval."""
    from baselines.rollout import episode_metrics, rollout
    from train.stats import aggregate
    from visform_env.io import write_json

    if episodes < 1:
        _fail(f"--episodes: expected >= 1, got {episodes}")
    if seed + episodes - 1 > MAX_SEED:
        _fail(f"--seed {seed} + --episodes {episodes}: the last seed exceeds {MAX_SEED}")
    cfg = _config(scenario, sets)
    factory, shielded, label = _policy(policy, shield, seed, trust_model)
    _check_out(out)
    seeds = list(range(seed, seed + episodes))
    from tqdm import tqdm

    desc = f"{label} on {cfg.name}, {episodes} episodes"
    with tqdm(total=cfg.episode.steps, desc=desc, unit="step", disable=not progress) as bar:
        rec = rollout(cfg, factory, seeds, shield=shielded, progress=lambda k: bar.update(1))
    per = [episode_metrics(rec, b) for b in range(episodes)]
    if episodes > 1 and _identical_episodes(per):
        _note(
            f"all {episodes} episodes are identical (the scenario, its start and the policy "
            "are deterministic), so every interval has zero width; --set initial.random=true "
            "(or camera noise) makes the seeds matter"
        )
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


def _identical_episodes(per: list[dict]) -> bool:
    """Whether every episode's metrics equal the first's (wall times aside, they are timing)."""

    def key(m: dict) -> dict:
        return {k: v for k, v in m.items() if not k.startswith("wall_time")}

    first = key(per[0])
    return all(key(m) == first for m in per[1:])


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
    from train.sweep import SweepSpec, run_sweep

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
    from train.bench import BenchSpec, PeerError, readme_parts, run_bench, update_readme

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
    from train.stress import POLICIES, run_stress, totals, write_outputs

    if jobs < 1:
        _fail(f"--jobs: expected >= 1, got {jobs}")
    if not (math.isfinite(duration) and duration > 0):
        _fail(f"--duration: expected a time > 0 s, got {duration}")
    try:
        done = []

        def progress(row: dict) -> None:
            done.append(row)
            typer.echo(f"[{len(done)}] {row['scenario']} {row['variant']} {row['policy']}: "
                       f"violations {row['violations']}, lost {row['lost_steps']}", err=True)

        rows = run_stress(quick, jobs, seeds, tuple(policies) if policies else POLICIES,
                          progress=progress, duration=duration)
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


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover - outside a command (while parsing)
        typer.secho("interrupted", err=True, fg="yellow")
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
