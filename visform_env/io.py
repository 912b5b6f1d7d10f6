"""Files the user keeps are never half-written: write to a temporary file, then rename."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_write(path: str | Path, write: Callable[[Any], None], mode: str = "w") -> Path:
    """Call ``write(fh)`` on a temporary file in the same folder, then rename it over ``path``.

    An interrupted write leaves the old file (if any) untouched and no temporary file behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file private (0600); give it the mode a plain open() would, or
        # keep the mode of the file it replaces
        umask = os.umask(0)
        os.umask(umask)
        mode_bits = path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~umask
        os.chmod(tmp, mode_bits)
        kwargs = {} if "b" in mode else {"newline": "", "encoding": "utf-8"}
        with os.fdopen(fd, mode, **kwargs) as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def jsonable(x: Any) -> Any:
    """Plain JSON data: numpy values as lists, nan as None, infinities as \"inf\"/\"-inf\"."""
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return jsonable(x.tolist())
    return x


def as_stored(x: Any) -> Any:
    """``x`` as ``write_json`` stores it and ``json.load`` reads it back (for comparing a
    configuration with one on disk)."""
    return json.loads(json.dumps(jsonable(x), allow_nan=False))


def write_json(path: str | Path, data: Any) -> Path:
    """Strict JSON (nan -> null, inf -> "inf"), written atomically."""
    text = json.dumps(jsonable(data), indent=2, sort_keys=False, allow_nan=False)
    return atomic_write(path, lambda fh: fh.write(text + "\n"))


def write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda fh: fh.write(text))


#: Per format, the metadata matplotlib would stamp that varies between runs or versions (the
#: PNG "Software" string names matplotlib's version; PDF and SVG carry the date): dropped so
#: the same figure gives the same bytes and regenerated figures leave a checkout clean.
_VOLATILE_METADATA = {
    "png": {"Software": None},
    "pdf": {"Creator": None, "Producer": None, "CreationDate": None},
    "svg": {"Creator": None, "Date": None},
}


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure atomically (format from the suffix), byte-for-byte the same
    for the same figure."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    metadata = _VOLATILE_METADATA.get(fmt)
    return atomic_write(
        path, lambda fh: fig.savefig(fh, format=fmt, dpi=dpi, metadata=metadata), mode="wb"
    )
