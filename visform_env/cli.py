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


def _fail(msg: str) -> None:
    typer.secho(f"error: {msg}", err=True, fg="red")
    raise typer.Exit(2)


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
def render(
    scenario: ScenarioOpt = "paper_triangle",
    out: Annotated[Path, typer.Option("--out", "-o", help="output .gif")] = Path("episode.gif"),
    policy: Annotated[str, typer.Option(help="random, nominal, cbf or a model.zip")] = "random",
    shield: Annotated[bool, typer.Option("--shield/--no-shield")] = False,
    seed: SeedOpt = 0,
    steps: Annotated[int, typer.Option(help="steps to render (0: whole episode)")] = 0,
    every: Annotated[int, typer.Option(help="render every n-th step")] = 2,
    sets: SetOpt = None,
) -> None:
    """Write an animation (GIF) of one episode, random actions by default."""
    from baselines.registry import resolve_policy
    from safety.shield import SafetyShield
    from visform_env.env import FormationEnv
    from visform_env.rendering import save_gif

    if out.suffix.lower() != ".gif":
        _fail(f"--out must end in .gif, got {str(out)!r}")
    if every < 1 or steps < 0:
        _fail("--every must be >= 1 and --steps >= 0")
    cfg = _config(scenario, sets)
    try:
        factory, shielded, _ = resolve_policy(policy, shield, seed)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
    env = FormationEnv(cfg, render_mode="rgb_array")
    if shielded:
        env = SafetyShield(env)
    pol = factory(env)
    obs, _ = env.reset(seed=seed)
    pol.reset(seed=seed)
    frames = [env.render()]
    k = 0
    from tqdm import tqdm

    total = steps or env.unwrapped.max_cycles
    with tqdm(total=total, desc=f"render {cfg.name}", unit="step") as bar:
        while env.agents and (not steps or k < steps):
            obs, *_ = env.step(pol.act(obs))
            k += 1
            bar.update()
            if k % every == 0:
                frames.append(env.render())
    fps = max(1, round(env.unwrapped.metadata["render_fps"] / every))
    save_gif(frames, out, fps=fps)
    env.close()
    typer.echo(f"wrote {out} ({len(frames)} frames, {fps} fps)")


@app.command()
def run(
    scenario: ScenarioOpt = "paper_single",
    policy: Annotated[str, typer.Option(help="nominal, cbf, random, zero or a model.zip")] = "cbf",
    shield: Annotated[bool, typer.Option("--shield/--no-shield", help="filter the policy")] = False,
    seed: SeedOpt = 0,
    sets: SetOpt = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("results/run"),
    animate: Annotated[bool, typer.Option(help="also write episode.gif")] = False,
) -> None:
    """One episode: metrics.json, timeseries.csv and plots in --out."""
    from baselines.registry import resolve_policy
    from baselines.rollout import episode_metrics, rollout, write_timeseries
    from visform_env.io import write_json
    from visform_env.plots import plot_barrier, plot_formation_error, plot_trajectory

    cfg = _config(scenario, sets)
    try:
        factory, shielded, label = resolve_policy(policy, shield, seed)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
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
    for key in (
        "min_barrier",
        "violation_fraction",
        "final_formation_error",
        "rms_formation_error",
        "shield_interventions",
        "infeasible_steps",
        "steps",
    ):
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

    bar = tqdm(total=9, desc="reproduce", unit="run")

    def progress(name: str, i: int, n: int) -> None:
        bar.set_postfix_str(name)
        bar.n = i
        bar.refresh()

    metrics = run_reproduce(out, progress)
    bar.n = bar.total
    bar.refresh()
    bar.close()
    for name, m in metrics.items():
        typer.echo(
            f"{name:<28} min h {m['min_barrier']:>9.4f}   final error "
            f"{m['final_formation_error']:.3f} m"
        )
    typer.echo(f"wrote {out}/REPRODUCTION.md and figures")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover
        typer.secho("interrupted", err=True, fg="yellow")
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
