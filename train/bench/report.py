"""``visform bench``'s outputs: the targets checked, the table printed, the README block.

What ``visform.train.bench.run`` measured (its ``bench.json`` dictionary) in, text out: each target
a figure or ratio of the same run with whether it is met, the plain-text table, and the README's
generated performance block between its two markers, rewritten atomically.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from visform.train.bench.run import BenchSpec


def targets(res: dict, spec: BenchSpec) -> dict[str, Any]:
    """The issue's targets, each a ratio or figure of this run, and whether it is met."""
    qp, env, peers, tr = res["qp"], res["env"], res["peers"], res["training"]
    out: dict[str, Any] = {}
    n_ref = "1024" if "1024" in qp["exact_batched_us"] else max(qp["exact_batched_us"], key=int)
    speedup = qp["qpsolvers_clarabel_us"] / qp["exact_batched_us"][n_ref]
    out["qp_speedup_vs_qpsolvers_clarabel"] = {"value": speedup, "target": ">= 100",
                                               "met": speedup >= 100}  # fmt: skip
    big = [k for k in qp["exact_batched_us"] if int(k) >= 1024]
    worst = max(qp["exact_batched_us"][k] for k in big) if big else math.nan
    out["qp_us_batched_n_ge_1024"] = {"value": worst, "target": "<= 0.5 us", "met": worst <= 0.5}
    rows = qp.get("m_rows", {"ns_per_qp": {}})  # an older bench.json has no m-row figure
    worst = max(rows["ns_per_qp"].values(), default=math.nan) / 1e3
    out["qp_us_batched_up_to_8_rows"] = {"value": worst, "target": "<= 1 us",
                                         "met": worst <= 1.0}  # fmt: skip
    single = env["single_steps_per_s"]["shield"]
    mpe = peers["mpe2"]
    ratio = single / mpe["steps_per_s"] if mpe else math.nan
    # issue 28: >= 3x on a quiet machine (issue 18's >= 2x was met)
    out["single_shield_vs_mpe2"] = {"value": ratio, "target": ">= 3", "met": ratio >= 3,
                                    "peer": _peer_name(mpe)}  # fmt: skip
    key = (
        "4096"
        if "4096" in env["batched_follower_steps_per_s"]
        else max(env["batched_follower_steps_per_s"], key=int)
    )
    rate = env["batched_follower_steps_per_s"][key]["shield"]
    out["batched_shield_follower_steps_per_s"] = {
        "B": int(key),
        "value": rate,
        "target": ">= 4e6",
        "met": rate >= 4e6,
    }
    vmas = peers["vmas"]
    vr = rate / vmas["agent_steps_per_s"] if vmas else math.nan
    out["batched_shield_vs_vmas"] = {"value": vr, "target": ">= 2", "met": vr >= 2,
                                     "peer": _peer_name(vmas)}  # fmt: skip
    per = env["bytes_per_copy_robot"]
    sizes = sorted(per, key=int)
    lo, hi = per[sizes[len(sizes) // 2]], per[sizes[-1]]
    out["memory_linear"] = {"bytes_per_copy_robot_mid": lo, "bytes_per_copy_robot_max": hi,
                            "ratio": hi / lo, "target": "ratio in [0.5, 2]",
                            "met": 0.5 <= hi / lo <= 2}  # fmt: skip
    share = tr["batched"]["env_share"]
    out["env_share_of_training"] = {"value": share, "target": "< 0.2", "met": share < 0.2}
    render = res.get("render")  # None without OpenCV; an older bench.json has no key
    fps = render["median"] if render else math.nan
    out["render_follower_frames_per_s"] = {"value": fps, "target": ">= 5000", "met": fps >= 5000,
                                           "size": "84x84"}  # fmt: skip
    rep = res.get("reproduce", {})  # quick mode: not measured
    r = rep["first_over_second_wall"] if rep.get("measured") else math.nan
    out["first_reproduce_vs_second"] = {"value": r, "target": "<= 2", "met": r <= 2}
    if rep.get("measured"):
        out["first_reproduce_vs_second"]["notice"] = rep["first"]["notice"]
    if spec.quick:
        for v in out.values():
            v["note"] = "quick mode: small sizes, not the targets' conditions"
    return out


def _peer_name(peer: dict[str, Any] | None, package: str = "") -> str:
    """``"mpe2 1.2.0 simple_spread_v4"``, or ``"PACKAGE not installed"``."""
    if peer is None:
        return f"{package or 'peer'} not installed"
    return f"{peer['package']} {peer['version']} {peer['scenario']}"


def format_table(res: dict) -> str:
    qp, env, peers, tr = res["qp"], res["env"], res["peers"], res["training"]
    lines = ["", "QP (2 rows), median us per solve:"]
    lines.append(f"  exact, one call per QP        {qp['exact_scalar_us']:10.3f}")
    for n, t in qp["exact_batched_us"].items():
        lines.append(f"  exact, batched N={n:<6}       {t:10.3f}")
    lines.append(f"  qpsolvers + Clarabel          {qp['qpsolvers_clarabel_us']:10.1f}")
    lines.append(f"  Clarabel direct, updates      {qp['clarabel_direct_us']:10.1f}")
    if "m_rows" in qp:
        r = qp["m_rows"]
        lines.append(f"  exact, batched N={r['instances']}, ns per QP by rows (share relaxed):")
        lines.append("    " + "   ".join(f"{m} rows {ns:7.0f} ({r['relaxed_share'][m]:.0%})"
                                         for m, ns in r["ns_per_qp"].items()))  # fmt: skip
    lines.append(f"\n{env['scenario']} ({env['followers']} followers), steps per second:")
    for key, label, fmt in (("single_steps_per_s", "PettingZoo env", ",.0f"),
                            ("single_steps_per_s_busy", "... a busy core beside it", ",.0f"),
                            ("single_core_us_per_step", "core us per step", ".1f")):  # fmt: skip
        if key in env:
            s = env[key]
            lines.append(f"  {label:<28}{s['bare']:12{fmt}}   behind shield {s['shield']:12{fmt}}")
    lines.append("  batched, follower-steps/s:")
    for B, r in env["batched_follower_steps_per_s"].items():
        lines.append(f"    B={B:<6} bare {r['bare']:14,.0f}   shield {r['shield']:14,.0f}")
    if "batched_core_ns_per_follower_step" in env:
        c = env["batched_core_ns_per_follower_step"]
        lines.append(f"  core ns per follower-step at B={c['B']}: bare {c['bare']:.0f}, "
                     f"shield {c['shield']:.0f}")  # fmt: skip
    if "crossover" in env:
        x = env["crossover"]
        lines.append("  behind the shield, one serial chunk vs split over the threads:")
        for B, r in x["follower_steps_per_s"].items():
            lines.append(f"    B={B:<6} serial {r['serial']:12,.0f}   parallel "
                         f"{r['parallel']:12,.0f}")  # fmt: skip
        lines.append(f"    threads first win at B={x['first_B_parallel_wins']} "
                     f"(PARALLEL_MIN {x['parallel_min']} followers)")  # fmt: skip
    mpe, vmas = peers["mpe2"], peers["vmas"]
    if mpe and "core_us_per_step" in mpe and "single_core_us_per_step" in env:
        lines.append(f"  core time behind the shield vs {_peer_name(mpe)}: "
                     f"{env['single_core_us_per_step']['shield']:.1f} vs "
                     f"{mpe['core_us_per_step']:.1f} us per step (x"
                     f"{mpe['core_us_per_step'] / env['single_core_us_per_step']['shield']:.2f})")
    lines.append("\npeers: " + "; ".join([
        f"{_peer_name(mpe)} {mpe['steps_per_s']:,.0f} steps/s" if mpe else _peer_name(mpe, "mpe2"),
        f"{_peer_name(vmas)} {vmas['agent_steps_per_s']:,.0f} agent-steps/s ({vmas['num_envs']} "
        "envs, CPU)" if vmas else _peer_name(vmas, "vmas"),
    ]))  # fmt: skip
    comp = res.get("compile", {})
    if comp.get("measured"):
        c, w = comp["cold"], comp["warm"]
        lines.append(f"\nfirst run (empty numba cache): {c['wall_s']:.1f} s wall, {c['cpu_s']:.1f}"
                     f" s CPU, {c['compile_s']:.1f} s compiling {c['compiles']} kernels; warm "
                     f"{w['wall_s']:.1f} s wall (x{comp['cold_over_warm_wall']:.1f})")  # fmt: skip
    rep = res.get("reproduce", {})
    if rep.get("measured"):
        f, g = rep["first"], rep["second"]
        slow = ", ".join(f"{n} {t:.1f}" for n, t in f["slowest"][:3])
        lines.append(f"\nvisform reproduce, first on a fresh install: {f['wall_s']:.1f} s wall "
                     f"({f['compile_s']:.1f} s compiling {f['compiles']} kernels: {slow}; "
                     f"notice {'shown' if f['notice'] else 'NOT shown'}); second "
                     f"{g['wall_s']:.1f} s (x{rep['first_over_second_wall']:.2f})")  # fmt: skip
    render = res.get("render")
    if render:
        lines.append(f"\ncamera images, {render['width']}x{render['height']} {render['color']}, "
                     f"{render['frames']:,} follower-frames a call on {render['threads']} "
                     f"threads: median {render['median']:,.0f} follower-frames/s (min "
                     f"{render['min']:,.0f}, max {render['max']:,.0f}); "
                     f"{render['per_cpu_s']:,.0f} a CPU-second")  # fmt: skip
    b, p = tr["batched"], tr["per_env"]
    lines.append(f"\nPPO: batched {b['steps_per_s']:,.0f} steps/s (env {b['env_share']:.0%} of "
                 f"time), per-env {p['steps_per_s']:,.0f} steps/s (env {p['env_share']:.0%}); "
                 f"x{tr['speedup']:.2f}")  # fmt: skip
    lines.append("\ntargets:")
    for name, t in res["targets"].items():
        val = t.get("value", t.get("ratio"))
        shown = f"{val:.4g}"
        if math.isnan(val):  # a peer not installed, or a figure this run did not measure
            shown = t.get("peer", "not measured")
        lines.append(f"  {'met' if t['met'] else 'NOT met':8} {name:40} {shown} "
                     f"(target {t['target']})")  # fmt: skip
    return "\n".join(lines)


# ----------------------------------------------------------------------------- README

#: the README's generated block lies between these lines
README_BEGIN = "<!-- visform bench: generated from docs/bench/bench.json, do not edit -->"
README_END = "<!-- end of visform bench -->"


def readme_block(res: dict) -> str:
    """The README's performance figures from a bench result: the table and whether each
    target is met."""
    lines = [README_BEGIN, "", "```", format_table(res).strip("\n"), "```", "", README_END]
    return "\n".join(lines)


def readme_parts(readme: str | Path) -> tuple[str, str]:
    """The text of ``readme`` before and after its generated block; ``ValueError`` when it is
    not a readable file with the block."""
    path = Path(readme)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{path}: cannot read the README ({e.strerror or e})") from None
    if README_BEGIN not in text or README_END not in text:
        raise ValueError(f"{path}: no generated bench block (the lines {README_BEGIN!r} and "
                         f"{README_END!r}) to replace")  # fmt: skip
    head, rest = text.split(README_BEGIN, 1)
    return head, rest.split(README_END, 1)[1]


def update_readme(res: dict, readme: str | Path) -> None:
    """Replace the generated block of ``readme`` with this result's (written atomically)."""
    from visform_env.io import write_text

    head, tail = readme_parts(readme)
    write_text(Path(readme), head + readme_block(res) + tail)
