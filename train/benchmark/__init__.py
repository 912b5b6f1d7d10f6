"""The benchmark: every controller on every scenario, and under imperfect cameras.

Which controller keeps its leaders in view and holds the formation best, at what cost, when
the camera is imperfect? A *cell* is one ``(scenario, policy, sweep, value)``: ``E`` seeded
episodes stepped together by ``visform.baselines.rollout.rollout`` and summarised per metric by a
mean and a Student-t 95% interval (``visform.train.stats.aggregate``). Base cells cross the
scenarios with the policies; sweep cells vary one camera or leader field of ``sweep_scenario``.

Cells run in parallel processes and are cached one JSON file each under ``out/cells`` (keyed by
a hash of what the cell computes), so an interrupted benchmark resumes where it stopped and
produces the same table. ``out`` then receives ``results.csv``, ``results.md``, the plots and
``benchmark.json`` (the resolved configuration), all written atomically.

One module per job: ``plan`` (the spec, sweeps, cells and seeds, validated before any work),
``run`` (the process pool, the cell cache, resume), ``report`` (the CSV, the markdown tables
and their prose) and ``plots`` (the figures). Policy names are ``visform.train.registry``'s.
"""

from visform.train.benchmark.plan import (
    BASE,
    DEFAULT_POLICIES,
    ID_COLUMNS,
    METRICS,
    NONDETERMINISTIC,
    SWEEP_POLICIES,
    SWEEPS,
    BenchmarkError,
    BenchmarkSpec,
    Cell,
    Job,
    Plan,
    Sweep,
    package_version,
    plan_benchmark,
)
from visform.train.benchmark.plots import plot_bars, plot_sweep
from visform.train.benchmark.report import (
    VIEW_TOLERANCE,
    calibration_paragraph,
    csv_columns,
    read_results,
    results_markdown,
    summary_lines,
    transfer_paragraph,
    write_outputs,
)
from visform.train.benchmark.run import WorkerError, check_out_dir, run_benchmark, run_job
from visform.train.registry import (
    SHIPPED_MODELS,
    ModelUnavailable,
    PolicyChoice,
    models_dir,
    parse_policy,
    policy_help,
    shipped_model,
)

__all__ = [
    "BASE",
    "DEFAULT_POLICIES",
    "ID_COLUMNS",
    "METRICS",
    "NONDETERMINISTIC",
    "SHIPPED_MODELS",
    "SWEEPS",
    "SWEEP_POLICIES",
    "VIEW_TOLERANCE",
    "BenchmarkError",
    "BenchmarkSpec",
    "Cell",
    "Job",
    "ModelUnavailable",
    "Plan",
    "PolicyChoice",
    "Sweep",
    "WorkerError",
    "calibration_paragraph",
    "check_out_dir",
    "csv_columns",
    "models_dir",
    "package_version",
    "parse_policy",
    "plan_benchmark",
    "plot_bars",
    "plot_sweep",
    "policy_help",
    "read_results",
    "results_markdown",
    "run_benchmark",
    "run_job",
    "shipped_model",
    "summary_lines",
    "transfer_paragraph",
    "write_outputs",
]
