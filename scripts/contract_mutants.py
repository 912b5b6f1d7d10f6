"""Targeted one-line mutants of the functions that carry the shield's contract (issue 23, item 5).

Not a test and not in CI (minutes). Each mutant (``MUTANTS``: file, the line as written, the
mutated line) is applied to a copy of the checkout in a temporary folder and the targeted tests
(``TESTS``) run there with ``NUMBA_DISABLE_JIT=1`` (no recompile per mutant); a mutant is killed
when they fail. Prints each mutant's fate and the score; exits 1 below ``--min-score``.
"second difference: last step not turned" is an equivalent mutant: the chord of a step at
constant input lies at half its turn, so turning it back by the whole turn leaves its
forward component unchanged (``cos(phi) dx + sin(phi) dy = dx``); it survives by design.

    PYTHONPATH=$PWD python scripts/contract_mutants.py
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: The targeted, fast tests (the contract's terms; the brute-force bound's example state).
TESTS = (
    "tests/test_contract_terms.py",
    "tests/test_barrier.py::test_displacement_bound_tightening",
    "tests/test_barrier.py::test_disc_gradient_bound_bounds_every_gradient_on_the_disc_and_is_tight_at_zero",
    "tests/test_barrier.py::test_disc_barrier_floor_bounds_h_on_the_disc_and_is_close_to_its_minimum",
    "tests/test_barrier.py::test_displacement_drop_is_the_smaller_bound_capped",
    "tests/test_filter_guarantee.py::test_rate_box_implies_the_following_leaders_bound",
    "tests/test_filter_guarantee.py::test_steady_turn_accel_is_the_held_inputs_second_difference",
    "tests/test_filter_guarantee.py::test_issue_23_example_state_is_no_longer_accepted_or_stays_inside",
    "tests/test_filter_guarantee.py::test_second_difference_matches_the_integrated_unicycle",
    "tests/test_contract.py::test_bad_contract_fails_naming_the_field_before_any_step",
)  # fmt: skip
#: The test that checks this file's own mutant lines exist: deselected while mutants run (a
#: mutant removes its line, so it would fail on every one and count each as killed).
SELF_CHECK = ("tests/test_contract_terms.py::"
              "test_every_mutant_of_contract_mutants_names_a_line_that_exists_once")
K, B, C, D, CAM = ("safety/filter_kernels.py", "safety/barrier.py", "visform_env/contract.py",
                   "visform_env/dynamics.py", "visform_env/camera.py")  # fmt: skip
#: (name, file, line as written, mutated line): the issue's five, and the new terms'.
MUTANTS = (
    ("delay dropped from j", K, "j + prm[P_DELAY_FRAMES] + age, state[i, S_VEL_AGE + s] - age,",
     "j + age, state[i, S_VEL_AGE + s] - age,"),
    ("margin dropped from the discrete target", B,
     "return max(0.0, margin + lam * (h - margin))", "return max(0.0, lam * h)"),
    ("rounding variance dropped", CAM, "ROUNDING_VARIANCE = 1.0 / 12.0", "ROUNDING_VARIANCE = 0.0"),
    ("small-angle threshold 1e-3 -> 1.0", D, "if abs(phi) < 1e-3:", "if abs(phi) < 1.0:"),
    ("velocity age dropped from e", K, "return 0.5 * a * dt**2 * j * (j + 1.0 + 2.0 * w)",
     "return 0.5 * a * dt**2 * j * (j + 1.0)"),
    ("e halved", K, "return 0.5 * a * dt**2 * j * (j + 1.0 + 2.0 * w)",
     "return 0.25 * a * dt**2 * j * (j + 1.0 + 2.0 * w)"),
    ("unknown velocity: speed term dropped", K, "return speed * dt * j + 0.5 * a * (j * dt) ** 2",
     "return 0.5 * a * (j * dt) ** 2"),
    ("disc: least depth at the centre", B, "    x0 = px - e\n", "    x0 = px\n"),
    ("disc: bearing without e", B, "M = a_m * (abs(py) + e) / x0 / a",
     "M = a_m * abs(py) / x0 / a"),
    ("disc: dh/dx without the m term", B, "gx = k * (ipow(M, k) + ipow(N, k)) / x0",
     "gx = k * ipow(N, k) / x0"),
    ("disc: dh/dy dropped", B, "return math.hypot(gx, gy)", "return gx"),
    ("tightening: displacement halved", B,
     "drop = min(e * disc_gradient_bound(px, py, e, a_m, a_n, hf, a, b, k),",
     "drop = min(0.5 * e * disc_gradient_bound(px, py, e, a_m, a_n, hf, a, b, k),"),
    ("floor: arcs at the centre's depth", B, "x = px - e * _ARC_COS[i]", "x = px"),
    ("floor: arcs at the centre's offset", B,
     "worst = max(worst, ipow(a_m * (ay + e * _ARC_SIN[i])", "worst = max(worst, ipow(a_m * ay"),
    ("floor: first arc's corner at its start", B,
     "_ARC_SIN = tuple(math.sin(0.5 * math.pi * (i + 1) / DISC_ARCS)",
     "_ARC_SIN = tuple(math.sin(0.5 * math.pi * i / DISC_ARCS)"),
    ("tightening: robust factor dropped", B, "out = robust * math.sqrt(max(var, 0.0))",
     "out = math.sqrt(max(var, 0.0))"),
    ("target: gamma dt not capped", B,
     "    lam = max(0.0, 1.0 - gamma * dt)\n    return max(0.0, margin",
     "    lam = 1.0 - gamma * dt\n    return max(0.0, margin"),
    ("rate box: steady turn ignored", K,
     "budget = max(accel * dt * dt * (1.0 - RATE_BOX_ROOM) - d0, 0.0)",
     "budget = max(accel * dt * dt * (1.0 - RATE_BOX_ROOM), 0.0)"),
    ("rate box: whole budget to v", K, "dv = budget / (2.0 * dt)", "dv = budget / dt"),
    ("rate box: turn term halved", K, "dw = budget / ((av + dv) * dt * dt) if av + dv > 0.0 else W",
     "dw = 2.0 * budget / ((av + dv) * dt * dt) if av + dv > 0.0 else W"),
    ("rate box: free-turn option mis-derived", K,
     "dv_free = (budget - av * dt * dt * W / 2.0) / (dt + dt * dt * W / 2.0)",
     "dv_free = budget / (dt + dt * dt * W / 2.0)"),
    ("station keeping: one leader_accel", C, "return turn + 2.0 * config.contract.leader_accel",
     "return turn + config.contract.leader_accel"),
    ("steady turn halved", C, "return 2.0 * abs(v) * math.sin(x) ** 2 / (x * dt)",
     "return abs(v) * math.sin(x) ** 2 / (x * dt)"),
    ("pixel variance: std not squared", CAM,
     "return pixel_std**2 + (ROUNDING_VARIANCE if round_pixels else 0.0)",
     "return pixel_std + (ROUNDING_VARIANCE if round_pixels else 0.0)"),
    ("second difference: last step not turned", K, "px = Tp.cos_phi * Tp.dx + Tp.sin_phi * Tp.dy",
     "px = Tp.dx"),
)  # fmt: skip
COPY = ("safety", "visform_env", "baselines", "train", "visform", "tests", "scripts",
        "pyproject.toml", "README.md", "CONTRIBUTING.md", "docs")  # fmt: skip


def run_tests(root: Path) -> bool:
    """Whether the targeted tests pass in ``root``."""
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1", "PYTHONPATH": str(root)}
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
           "-W", "ignore::RuntimeWarning", "--deselect", SELF_CHECK, *TESTS]  # fmt: skip
    return subprocess.run(cmd, cwd=root, env=env, capture_output=True).returncode == 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--min-score", type=float, default=0.9)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "repo"
        for name in COPY:
            src = ROOT / name
            (shutil.copytree if src.is_dir() else shutil.copy2)(src, root / name)
        if not run_tests(root):
            print("the targeted tests fail on the unmutated code")
            return 2
        killed, survivors = 0, []
        for name, rel, old, new in MUTANTS:
            path = root / rel
            text = path.read_text()
            if text.count(old) != 1:
                print(f"{name}: the line is not found once in {rel}")
                return 2
            path.write_text(text.replace(old, new))
            try:
                dead = not run_tests(root)
            finally:
                path.write_text(text)
            killed += dead
            if not dead:
                survivors.append(name)
            print(f"{'killed ' if dead else 'SURVIVED'}  {name} ({rel})", flush=True)
    score = killed / len(MUTANTS)
    print(f"{killed} of {len(MUTANTS)} killed, score {score:.0%}; survivors: "
          f"{', '.join(survivors) or 'none'}")
    return 0 if score >= args.min_score else 1


if __name__ == "__main__":
    sys.exit(main())
