"""The ``visform`` command line. Every ``--set section.field=value`` maps onto the scenario's
frozen dataclasses (``visform_env.config``), exactly as TOML files and Python keywords do.

Conventions shared by every command: the default scenario is ``DEFAULT_SCENARIO``; output goes
to ``results/<command>`` unless ``--out`` says otherwise, and ``--out`` is checked (a folder,
writable, space left) before any work; long work shows a progress bar (``--progress/
--no-progress``). A user's mistake (a bad value, file or folder) ends in one ``error:`` line on
stderr and exit status 2; anything else is a bug, reported in one line with exit status 1, its
traceback shown with ``visform --debug ...``. The commands that learn and evaluate are in
``visform.cli_train``, those that run grids in ``visform.cli_bench``; both register on ``app``.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from typing import Annotated

import typer

from train.hparams import MAX_SEED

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
    from visform_env.scenario import load_scenario

    return load_scenario(scenario, sets or ())


@_command()
def scenarios() -> None:
    """List the bundled scenarios, one line each."""
    from visform_env.scenario import list_scenarios, load_scenario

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


# the heavier commands live beside this module; importing them registers them on ``app``, in
# this order (``--help`` lists commands as registered)
from visform import cli_train  # noqa: E402, F401, I001
from visform import cli_bench  # noqa: E402, F401, I001


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover - outside a command (while parsing)
        typer.secho("interrupted", err=True, fg="yellow")
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
