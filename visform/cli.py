"""The ``visform`` command line. Every ``--set section.field=value`` maps onto the scenario's
frozen dataclasses (``visform_env.config``), exactly as TOML files and Python keywords do.

Conventions shared by every command (``visform.cli_common``, where the shared options and
error handling live): the default scenario is ``DEFAULT_SCENARIO``; output goes to
``results/<command>`` unless ``--out`` says otherwise, and ``--out`` is checked (a folder,
writable, space left) before any work; long work shows a progress bar (``--progress/
--no-progress``); ``--seeds`` is a list of seeds and ``--jobs/-j`` every core by default. Exit
status 0 when done, 1 for a bug (one line; the traceback with ``visform --debug ...``), 2 for
a user's mistake (one ``error:`` line on stderr), 3 when a check or the stress grid found a
failure, 130 when interrupted. This module holds the app and the light commands; the commands
that learn and evaluate are in ``visform.cli_train``, those that run grids in
``visform.cli_bench``, each a ``Commands`` list this module registers on ``app``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from visform import cli_bench, cli_train
from visform.cli_common import (
    DEFAULT_SCENARIO,
    EXIT_FOUND,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    MIN_FREE_MB,
    POLICY_HELP,
    SEEDS_HELP,
    Commands,
    ProgressOpt,
    ScenarioOpt,
    SeedOpt,
    SetOpt,
    TrustOpt,
    check_out,
    fail,
    install_log_handler,
    list_options,
    load_config,
    parse_seeds,
    resolve_policy,
)

__all__ = ["DEFAULT_SCENARIO", "MIN_FREE_MB", "app", "main"]

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="visform: vision-based formation control under camera FOV limits, with a CBF shield. "
    "Exit status: 0 done, 1 a bug, 2 a user's mistake, 3 a check or the stress grid found a "
    "failure, 130 interrupted.",
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # usage errors as plain lines ("Error: ..."), not a drawn box
)

#: The light commands, defined here; the others are ``cli_train``'s and ``cli_bench``'s.
commands = Commands()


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
    install_log_handler()


@commands.command()
def scenarios() -> None:
    """List the bundled scenarios, one line each."""
    from visform_env.scenario import list_scenarios, load_scenario

    for name, desc in list_scenarios().items():
        cfg = load_scenario(name)
        n = len(cfg.formation_graph.names)
        typer.echo(f"{name:<20} {n:>2} robots  {desc}")


@commands.command(cls=list_options("--seeds"))
def check(
    scenario_arg: Annotated[
        str | None,
        typer.Argument(
            metavar="[SCENARIO]", help="the scenario, as --scenario (kept for older scripts)"
        ),
    ] = None,
    scenario: ScenarioOpt = DEFAULT_SCENARIO,
    seeds: Annotated[
        list[str] | None,
        typer.Option(metavar="SEEDS", help=f"the shielded rollouts' {SEEDS_HELP} (default 0..2)"),
    ] = None,
    progress: ProgressOpt = True,
) -> None:
    """Check a scenario: PettingZoo's and Gymnasium's API tests, a seeded determinism check
    and shielded rollouts; prints each result and exits 3 if any failed (2 if the scenario
    does not load)."""
    from tqdm import tqdm

    from visform.check import CHECKS, check_scenario

    if scenario_arg is not None:
        if scenario != DEFAULT_SCENARIO and scenario != scenario_arg:
            fail(f"two scenarios: {scenario_arg!r} and --scenario {scenario!r}; give one")
        scenario = scenario_arg
    chosen = parse_seeds(seeds) or (0, 1, 2)
    with tqdm(total=len(CHECKS), desc=f"check {scenario}", unit="check",
              disable=not progress) as bar:  # fmt: skip

        def done(name: str) -> None:
            bar.set_postfix_str(name)
            bar.update()

        report = check_scenario(scenario, seeds=chosen, raise_on_failure=False, progress=done)
    typer.echo(report.format())
    if report.results[0].status != "ok":  # the file did not load: the user's mistake
        raise typer.Exit(EXIT_USAGE)
    if not report.ok:
        raise typer.Exit(EXIT_FOUND)


@commands.command()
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
    camera: Annotated[str | None, typer.Option(
        help="a follower whose rendered camera image ([image]) is drawn beside the view")] = None,
) -> None:
    """Write an animation (GIF) of one episode (the whole episode unless --steps), random
    actions by default. The world view's limits are fixed over the whole animation."""
    import copy

    import numpy as np
    from tqdm import tqdm

    from visform.safety.shield import SafetyShield
    from visform_env.parallel import FormationEnv
    from visform_env.rendering import Renderer, save_gif

    if out.suffix.lower() != ".gif":
        fail(f"--out must end in .gif, got {str(out)!r}")
    if every < 1 or steps < 0:
        fail("--every must be >= 1 and --steps >= 0")
    cfg = load_config(scenario, sets)
    factory, shielded, _ = resolve_policy(policy, shield, seed, trust_model)
    check_out(out, "file")
    env = FormationEnv(cfg)
    if camera is not None:  # before the episode: a wrong name fails at once
        from visform_env.camera_image import beside, follower_index, follower_views

        try:
            follower_index(env.core, camera)
        except ValueError as e:
            fail(str(e))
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
    if camera is not None:
        views = follower_views(cfg, base.core, camera, np.stack([s.poses[0] for s, _ in shots]))
        frames = [beside(fr, v) for fr, v in zip(frames, views, strict=True)]
    fps = max(1, round(base.metadata["render_fps"] / every))
    save_gif(frames, out, fps=fps)
    typer.echo(f"wrote {out} ({len(frames)} frames over {k * cfg.drive().dt:g} s, {fps} fps)")


@commands.command()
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
    from visform.baselines.rollout import (
        HEADLINE_METRICS,
        episode_metrics,
        rollout,
        write_timeseries,
    )
    from visform_env.io import write_json
    from visform_env.plots import plot_barrier, plot_formation_error, plot_trajectory

    cfg = load_config(scenario, sets)
    factory, shielded, label = resolve_policy(policy, shield, seed, trust_model)
    check_out(out)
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
    from visform.safety.barrier import describe_barrier

    for key in HEADLINE_METRICS:
        if key == "min_barrier":
            typer.echo(f"{key:<24} {describe_barrier(m[key], 6)}")
            continue
        typer.echo(
            f"{key:<24} {m[key]:.6g}" if isinstance(m[key], float) else f"{key:<24} {m[key]}"
        )
    typer.echo(f"wrote {out}/")


@commands.command()
def reproduce(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path(
        "results/reproduce"
    ),
    progress: ProgressOpt = True,
) -> None:
    """Regenerate the paper's Figs. 2-6 and REPRODUCTION.md."""
    from visform.safety.filter import compile_filter_ahead

    compile_filter_ahead()  # a fresh install: the filter compiles on the other core meanwhile
    from tqdm import tqdm

    from visform.baselines.reproduce import reproduce as run_reproduce
    from visform.safety.barrier import describe_barrier

    check_out(out)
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


# ``--help`` lists the commands as registered: the light ones, then training's, then the grids'
for group in (commands, cli_train.commands, cli_bench.commands):
    group.register(app)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover - outside a command (while parsing)
        typer.secho("interrupted", err=True, fg="yellow")
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":  # pragma: no cover
    main()
