"""Files the user keeps are never half-written: write to a temporary file, then rename."""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import secrets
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


# ----------------------------------------------------------------------------- manifests
# A folder of files that belong together (a checkpoint, a trained model) carries a
# ``manifest.json``, written last, holding the SHA-256 and size of every file. It proves the
# folder complete and consistent: a file written after the manifest (a kill between two files),
# truncated, missing or from another folder no longer matches it. The manifest is also signed
# (HMAC-SHA256) with a key private to this user, so a folder from elsewhere, whose manifest
# anyone could have written, is recognisable as not made here: its pickles are not opened
# unless the caller says it trusts them.

MANIFEST = "manifest.json"
MANIFEST_FORMAT = 1


class ManifestError(ValueError):
    """A folder whose manifest is missing, damaged or does not match its files."""


class UntrustedError(ManifestError):
    """A folder whose manifest matches its files but was not signed on this account."""


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def key_path() -> Path:
    """The signing key: ``$VISFORM_KEY_FILE``, else ``$XDG_DATA_HOME/visform/manifest.key``."""
    if os.environ.get("VISFORM_KEY_FILE"):
        return Path(os.environ["VISFORM_KEY_FILE"])
    base = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    return base / "visform" / "manifest.key"


def _signing_key() -> bytes:
    """This account's key, made on first use (private file; a second process racing to make
    it gets the first one's: the key is linked into place only when completely written)."""
    path = key_path()
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".manifest.key.", dir=path.parent)  # mode 0600
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(secrets.token_hex(32).encode())
            try:
                os.link(tmp, path)
            except FileExistsError:
                pass
        finally:
            Path(tmp).unlink(missing_ok=True)
    key = path.read_bytes().strip()
    if len(key) < 32:
        raise ManifestError(f"signing key {str(path)!r} is damaged (remove it to make a new one)")
    return key


def _signature(data: dict) -> str:
    body = {k: v for k, v in data.items() if k != "signature"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    return hmac.new(_signing_key(), text, hashlib.sha256).hexdigest()


def write_manifest(
    folder: str | Path, names: list[str] | tuple[str, ...], sign: bool = True, **extra: Any
) -> Path:
    """Hash ``names`` (files in ``folder``) into a ``manifest.json``, signed unless ``sign`` is
    False (the shipped models: trusted by where they are), written atomically and after every
    file it lists; ``extra`` (JSON data) is recorded with them."""
    folder = Path(folder)
    files = {n: {"sha256": sha256_file(folder / n), "bytes": (folder / n).stat().st_size}
             for n in names}  # fmt: skip
    data = as_stored({"format": MANIFEST_FORMAT, **extra, "files": files})
    if sign:
        data["signature"] = _signature(data)
    return write_json(folder / MANIFEST, data)


def read_manifest(folder: str | Path, required: tuple[str, ...] = (), trust: bool = False) -> dict:
    """The manifest of ``folder`` once every file it lists (and every name in ``required``)
    matches it; raises ``ManifestError`` naming the first file that does not. Unless ``trust``,
    the manifest must also carry this account's signature (``UntrustedError`` otherwise).
    Reads no file but the manifest and the hashed bytes: nothing is unpickled."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise ManifestError(f"{str(path)!r}: missing (the folder is incomplete or not verified)")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ManifestError(f"{str(path)!r} is damaged (not valid JSON: {e})") from None
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(files, dict) or data.get("format") != MANIFEST_FORMAT:
        raise ManifestError(f"{str(path)!r} lists no file hashes (an older or foreign manifest)")
    for name in required:
        if name not in files:
            raise ManifestError(f"{str(path)!r} does not list {name!r}")
    for name, rec in files.items():
        f = folder / name
        if Path(name).name != name or not isinstance(rec, dict):
            raise ManifestError(f"{str(path)!r}: bad entry {name!r}")
        if not f.is_file():
            raise ManifestError(f"{str(f)!r}: missing (listed in {str(path)!r})")
        if f.stat().st_size != rec.get("bytes") or sha256_file(f) != rec.get("sha256"):
            raise ManifestError(
                f"{str(f)!r} does not match {str(path)!r} (truncated, changed, or written "
                "after the manifest)"
            )
    signature = data.get("signature")
    if trust:  # the caller vouches for the source: the key is not needed (nor made)
        return data
    if not (
        isinstance(signature, str)
        and hmac.compare_digest(signature.encode(), _signature(data).encode())
    ):
        raise UntrustedError(
            f"{str(folder)!r} was not written by visform on this account (its manifest is not "
            "signed here); its pickle files can run arbitrary code when loaded"
        )
    return data
