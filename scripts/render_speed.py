"""Rendering speed: follower-frames/s of the batched camera-image renderer.

    python scripts/render_speed.py [--scenario paper_triangle] [--size 84x84] [--copies 1024]

Renders every follower's image of ``--copies`` copies at once (``ImageCamera.render``, numba's
threads over frames) ``--repeats`` times after one warm-up and prints the median, min and max
rates, and the median frames a CPU-second of the process (all its threads): on a loaded machine
the wall-clock rate is what the process got, the CPU rate x cores what two free cores would.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numba
import numpy as np

from visform_env.camera_image import ImageCamera
from visform_env.core import FormationCore
from visform_env.scenario import load_scenario


def measure(scenario: str, width: int, height: int, copies: int, repeats: int,
            color: str = "gray") -> dict[str, float]:  # fmt: skip
    """Follower-frames/s of ``repeats`` batched renders (after a warm-up)."""
    cfg = load_scenario(scenario, image={"observation": "image", "width": width,
                                         "height": height, "color": color})  # fmt: skip
    core = FormationCore(cfg)
    state = core.new_state(copies)
    core.reset(state, [np.random.default_rng(s) for s in range(copies)])
    cam = ImageCamera(cfg, core.names, core.followers, core.leader)
    cam.render(state.poses)  # compile / load the kernel
    rates, per_cpu = [], []
    frames = copies * core.n_followers
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        cam.render(state.poses)
        rates.append(frames / (time.perf_counter() - t0))
        per_cpu.append(frames / (time.process_time() - c0))
    return {"median": statistics.median(rates), "min": min(rates), "max": max(rates),
            "per_cpu_s": statistics.median(per_cpu), "frames": frames,
            "threads": numba.get_num_threads()}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="paper_triangle")
    p.add_argument("--size", default="84x84", help="WIDTHxHEIGHT")
    p.add_argument("--copies", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--color", default="gray", choices=("gray", "rgb"))
    a = p.parse_args(argv)
    w, h = (int(x) for x in a.size.lower().split("x"))
    r = measure(a.scenario, w, h, a.copies, a.repeats, a.color)
    print(f"{a.scenario} {w}x{h} {a.color}: {r['frames']} follower-frames a call, "
          f"{r['threads']} threads: median {r['median']:,.0f} follower-frames/s "
          f"(min {r['min']:,.0f}, max {r['max']:,.0f}, {a.repeats} runs); "
          f"{r['per_cpu_s']:,.0f} a CPU-second (what each core gives unshared)")  # fmt: skip


if __name__ == "__main__":
    main()
