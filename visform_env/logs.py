"""visform's ``logging`` hierarchy: every library message goes to a logger under ``visform``.

The library never prints to stderr: a notice (the first compile of a cold kernel cache, a
damaged cache file removed) is a ``WARNING``, progress of long runs (benchmark cells, sweep
trials) an ``INFO``, each on the logger ``visform.<module>``. With no logging set up, Python
shows warnings on stderr as bare messages (its last-resort handler), as visform printed them
before; the ``visform`` command line installs its own handler and shows ``INFO`` too. To
silence visform in RLlib or TorchRL workers, or anywhere::

    import logging
    logging.getLogger("visform").setLevel(logging.ERROR)
"""

from __future__ import annotations

import logging

#: The root of visform's loggers.
ROOT = "visform"


def get_logger(module: str) -> logging.Logger:
    """The logger of ``module`` (its ``__name__``) under ``visform``: ``visform_env.jit`` logs
    to ``visform.visform_env.jit``, ``visform.train.sweep`` to itself."""
    name = module if module == ROOT or module.startswith(f"{ROOT}.") else f"{ROOT}.{module}"
    return logging.getLogger(name)
