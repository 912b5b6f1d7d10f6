"""A mutation run with mutmut over the functions that carry the shield's contract (issue 23,
item 5): every mutant mutmut makes of their lines, against the tests that pin the terms.

Not a test and not in CI (tens of minutes). mutmut 2 (``mutmut==2.5.1``, the ``dev`` extra):
mutmut 3 skips decorated functions, and every term lives in a ``@njit`` kernel. The checkout is
copied to a temporary folder (mutmut edits files in place), a ``mutmut_config.py`` written there
skips every mutant outside ``TARGETS`` (``pre_mutation``), and the targeted tests (``TESTS``)
run with ``NUMBA_DISABLE_JIT=1`` (the kernels run as Python: no recompile per mutant). Prints
the score (killed over killed + survived; skipped mutants are outside the targets) and every
survivor as a diff; exits 1 below ``--min-score``.

    PYTHONPATH=$PWD python scripts/contract_mutmut.py
    PYTHONPATH=$PWD python scripts/contract_mutmut.py --only safety/estimation.py
"""

from __future__ import annotations

import argparse
import ast
import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from contract_mutants import COPY, SELF_CHECK, TESTS  # noqa: E402

#: The contract's terms: per file, the functions (``Class.method`` for a method) and module
#: constants whose lines are mutated.
TARGETS = {
    "safety/barrier.py": ("discrete_target_point", "disc_gradient_bound", "barrier_tightening",
                          "discrete_target", "TIGHTENING_CAP", "disc_barrier_floor",
                          "displacement_drop", "DISC_ARCS", "_ARC_COS", "_ARC_SIN"),
    "safety/filter_kernels.py": ("unseen_displacement", "second_difference_point",
                                 "rate_box_point", "RATE_BOX_ROOM"),
    "visform_env/camera.py": ("ROUNDING_VARIANCE", "pixel_variance"),
    "visform_env/contract.py": ("Contract.focal_error", "steady_turn_accel",
                                "station_keeping_accel", "default_follower_leader_accel",
                                "FOLLOWER_LEADER_ACCEL"),
    "visform_env/dynamics.py": ("step_terms",),
    "safety/estimation.py": ("bound_speed_point", "gap_velocity_point"),
}  # fmt: skip
#: The tests that pin those terms: ``contract_mutants``', the tracker's speed bound's and its
#: gap difference's.
MUTMUT_TESTS = (*TESTS, "tests/test_estimation.py::"
                "test_bound_speed_point_never_moves_the_estimate_away_from_a_velocity_within_the_bound",
                "tests/test_estimation.py::test_after_a_gap_the_velocity_is_the_mean_over_it",
                "tests/test_estimation.py::"
                "test_bound_speed_point_caps_the_velocity_trace_at_four_vmax_squared",
                "tests/test_dynamics.py::"
                "test_step_terms_series_match_the_closed_forms_to_rounding_below_the_threshold")
#: Lines outside those functions that carry a term: the horizon ``j = 1 + D + age`` (and the
#: robust target's ``D + age``), the velocity age ``W = (g - 1) / 2`` a detection after a gap
#: leaves (``filter_kernels._pre_one``), the robust target (``_setup_one``).
LINES = {"safety/filter_kernels.py": (
    "j + prm[P_DELAY_FRAMES] + age, state[i, S_VEL_AGE + s] - age,",
    "for at, j in ((W_V, 1.0), (W_V_NOW, 0.0)):",
    "h_rob = h - displacement_drop(h, x, y, work[i, W_V_NOW + s], a_m, a_n, hf, a, b, k)",
    "work[i, W_TARGET + s] = discrete_target_point(max(h_rob, min(h, 0.0)), cbf_rate, dt,",
    "state[i, S_VEL_AGE + s] = 0.5 * prev",
)}  # fmt: skip


def target_lines(path: Path, names: tuple[str, ...], lines: tuple[str, ...] = ()) -> list[int]:
    """The 1-based line numbers of ``names`` in ``path`` (bodies without their docstrings) and
    of the lines containing one of ``lines``; fails if a name or a line is missing."""
    text = path.read_text()
    tree = ast.parse(text)
    found: dict[str, ast.AST] = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            found[node.name] = node
        elif isinstance(node, ast.ClassDef):
            for sub in node.body:
                if isinstance(sub, ast.FunctionDef):
                    found[f"{node.name}.{sub.name}"] = sub
        elif isinstance(node, ast.Assign):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    found[t.id] = node
    out: set[int] = set()
    for name in names:
        if name not in found:
            raise SystemExit(f"{path}: no {name}")
        node = found[name]
        body = getattr(node, "body", [node])
        if (isinstance(node, ast.FunctionDef) and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)):  # fmt: skip
            body = body[1:]  # the docstring is no term
        out.update(range(body[0].lineno, node.end_lineno + 1))
    for needle in lines:
        hits = [k + 1 for k, line in enumerate(text.splitlines()) if needle in line]
        if len(hits) != 1:
            raise SystemExit(f"{path}: {needle!r} found {len(hits)} times")
        out.update(hits)
    return sorted(out)


#: mutmut 2's status names in its cache, as this script counts them.
STATUSES = {"ok_killed": "killed", "bad_survived": "survived", "bad_timeout": "timeout",
            "ok_suspicious": "suspicious", "skipped": "skipped", "untested": "untested"}


def mutant_ids(cache: Path) -> dict[str, list[int]]:
    """The mutant ids of each status (``STATUSES``' values), read from mutmut's own cache
    (sqlite): its ``results`` text lists an interrupted run's untested mutants in a section of
    ranges that parsing it counted as survivors."""
    ids: dict[str, list[int]] = {k: [] for k in STATUSES.values()}
    with sqlite3.connect(cache) as db:
        for mid, status in db.execute("select id, status from Mutant order by id"):
            ids[STATUSES.get(status, "untested")].append(int(mid))
    return ids


CONFIG = '''"""Written by scripts/contract_mutmut.py: mutate only the contract's terms."""
KEEP = {keep!r}


def pre_mutation(context):
    if context.current_line_index + 1 not in KEEP.get(context.filename, ()):
        context.skip = True
'''


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--min-score", type=float, default=0.9)
    ap.add_argument("--timeout-factor", type=float, default=10.0,
                    help="a mutant times out after this many times the clean run, plus 30 s "
                    "(generous: on a loaded machine a tighter limit counts slow runs as kills)")
    ap.add_argument("--only", nargs="*", default=None, metavar="FILE",
                    help="mutate only these files of TARGETS (a loaded machine can run the "
                    "targets in parts)")
    args = ap.parse_args(argv)
    targets = TARGETS
    if args.only is not None:
        unknown = sorted(set(args.only) - set(TARGETS))
        if unknown or not args.only:
            print(f"--only: expected some of {sorted(TARGETS)}, got {args.only}")
            return 2
        targets = {f: TARGETS[f] for f in args.only}
    mutmut = shutil.which("mutmut")
    if mutmut is None:
        print("mutmut is not installed: pip install 'mutmut==2.5.1' (the dev extra)")
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "repo"
        for name in COPY:
            src = ROOT / name
            (shutil.copytree if src.is_dir() else shutil.copy2)(src, root / name)
        keep = {f: target_lines(root / f, names, LINES.get(f, ())) for f, names in targets.items()}
        (root / "mutmut_config.py").write_text(CONFIG.format(keep=keep))
        env = {**os.environ, "NUMBA_DISABLE_JIT": "1", "PYTHONPATH": str(root)}
        runner = (f"{sys.executable} -m pytest -q -x -p no:cacheprovider -W "
                  f"ignore::RuntimeWarning --deselect {SELF_CHECK} "
                  f"{' '.join(MUTMUT_TESTS)}")  # fmt: skip
        cmd = [mutmut, "run", "--paths-to-mutate", ",".join(targets), "--runner", runner,
               "--simple-output", "--no-progress", "--test-time-multiplier",
               str(args.timeout_factor), "--test-time-base", "30"]  # fmt: skip
        subprocess.run(cmd, cwd=root, env=env)
        ids = mutant_ids(root / ".mutmut-cache")
        counts = {k: len(v) for k, v in ids.items()}
        for mid in ids["survived"]:
            diff = subprocess.run([mutmut, "show", str(mid)], cwd=root, env=env,
                                  capture_output=True, text=True).stdout  # fmt: skip
            print(f"SURVIVED {mid}:\n{diff}")
    # a timed-out mutant hangs the tests: the tests caught it
    killed = counts["killed"] + counts["timeout"] + counts["suspicious"]
    total = killed + counts["survived"]
    score = killed / total if total else 0.0
    print(f"mutmut over {sum(len(v) for v in keep.values())} lines of the contract's terms: "
          f"{killed} of {total} killed ({counts['timeout']} by timeout), score {score:.1%}; "
          f"{counts['survived']} survived ({counts['skipped']} outside the targets skipped, "
          f"{counts['untested']} not run)")
    return 0 if score >= args.min_score else 1


if __name__ == "__main__":
    sys.exit(main())
