"""``visform_env.logs``: library messages go to the ``visform`` logger hierarchy (RLlib and
TorchRL workers silence them with one line), and the CLI shows them as before."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from visform.cli_common import install_log_handler
from visform_env.logs import ROOT, get_logger

REPO = Path(__file__).resolve().parents[1]


def test_every_module_logs_under_visform():
    assert get_logger("visform_env.jit").name == "visform.visform_env.jit"
    assert get_logger("visform.train.sweep").name == "visform.train.sweep"
    assert get_logger("visform").name == ROOT == "visform"
    assert get_logger("visformer.x").name == "visform.visformer.x"  # a prefix is not enough
    assert get_logger("visform_env.jit").parent is logging.getLogger("visform")


def test_the_library_prints_nothing_to_stderr_itself():
    """No ``print(..., file=sys.stderr)`` / ``sys.stderr.write`` below the CLI."""
    offenders = [
        f"{path.relative_to(REPO)}:{n}"
        for layer in ("visform_env", "safety", "baselines", "train")
        for path in sorted((REPO / layer).rglob("*.py"))
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if "file=sys.stderr" in line or "sys.stderr.write" in line
    ]
    assert offenders == []


def _cold_run(tmp_path: Path, before: str) -> subprocess.CompletedProcess:
    code = before + textwrap.dedent("""
        import numpy as np
        from visform_env.camera import project
        from visform_env.scenario import load_scenario
        project(np.ones((3, 2)), load_scenario("paper_triangle").camera.intrinsics())
    """)
    env = {**os.environ, "PYTHONPATH": str(REPO), "NUMBA_CACHE_DIR": str(tmp_path)}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=600, cwd=REPO)  # fmt: skip


def test_a_worker_silences_the_cold_cache_notice_with_one_line(tmp_path):
    quiet = _cold_run(tmp_path / "a", "import logging\nlogging.getLogger('visform')"
                      ".setLevel(logging.ERROR)\n")  # fmt: skip
    assert quiet.returncode == 0, quiet.stderr[-2000:]
    assert "compiling kernels" not in quiet.stderr
    shown = _cold_run(tmp_path / "b", "")  # no logging set up: Python's last resort shows it
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert shown.stderr.startswith("visform: compiling kernels (first run only, about ")


def test_the_cli_shows_info_as_bare_lines(capsys):
    logger = logging.getLogger(ROOT)
    saved = (logger.handlers[:], logger.level, logger.propagate)
    try:
        install_log_handler()
        install_log_handler()  # once
        get_logger("visform.train.sweep").info("trial 1/4 done")
        get_logger("visform_env.jit").debug("not shown")
        assert capsys.readouterr().err == "trial 1/4 done\n"
    finally:
        logger.handlers[:], logger.level, logger.propagate = saved
