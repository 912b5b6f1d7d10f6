"""Files the user keeps (visform_env.io): atomic writes and strict JSON."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest
from matplotlib.figure import Figure

from visform_env.io import atomic_write, save_figure, write_json, write_text


class Boom(Exception):
    pass


def _strict_loads(text: str):
    def reject(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=reject)


def test_atomic_write_replaces_the_file(tmp_path):
    path = tmp_path / "out.txt"
    path.write_text("old")
    assert atomic_write(path, lambda fh: fh.write("new")) == path
    assert path.read_text() == "new"
    assert os.listdir(tmp_path) == ["out.txt"]


@pytest.mark.parametrize("exc", [Boom("half-way"), KeyboardInterrupt()])
def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, exc):
    path = tmp_path / "metrics.json"
    path.write_text("old contents")

    def writer(fh):
        fh.write("partial new contents")
        fh.flush()
        raise exc

    with pytest.raises(type(exc)):
        atomic_write(path, writer)
    assert path.read_text() == "old contents"
    assert os.listdir(tmp_path) == ["metrics.json"]


def test_failed_first_write_creates_nothing(tmp_path):
    path = tmp_path / "sub" / "new.csv"

    def writer(fh):
        fh.write("x")
        raise Boom

    with pytest.raises(Boom):
        atomic_write(path, writer)
    assert not path.exists()
    assert os.listdir(tmp_path / "sub") == []  # the folder is made, nothing left in it


def test_atomic_write_binary_and_nested_folders(tmp_path):
    path = tmp_path / "a" / "b" / "blob.bin"
    atomic_write(path, lambda fh: fh.write(b"\x00\x01\x02"), mode="wb")
    assert path.read_bytes() == b"\x00\x01\x02"


def test_text_is_utf8_with_untranslated_newlines(tmp_path):
    path = write_text(tmp_path / "r.md", "R2\u2192R1\nline 2\r\n")
    assert path.read_bytes() == "R2\u2192R1\nline 2\r\n".encode()


def test_write_json_is_strict_json(tmp_path):
    data = {
        "nan": float("nan"),
        "inf": math.inf,
        "minus_inf": -math.inf,
        "np_nan32": np.float32("nan"),
        "np_inf64": np.float64("inf"),
        "array": np.array([1.5, np.nan, np.inf]),
        "int64": np.int64(7),
        "bool": np.bool_(True),
        "tuple": (1, 2.5),
        "nested": {"x": [float("nan"), {"y": -math.inf}], 3: "int key"},
        "plain": "text",
        "none": None,
    }
    path = write_json(tmp_path / "m.json", data)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    got = _strict_loads(text)
    assert got == {
        "nan": None,
        "inf": "inf",
        "minus_inf": "-inf",
        "np_nan32": None,
        "np_inf64": "inf",
        "array": [1.5, None, "inf"],
        "int64": 7,
        "bool": True,
        "tuple": [1, 2.5],
        "nested": {"x": [None, {"y": "-inf"}], "3": "int key"},
        "plain": "text",
        "none": None,
    }
    assert text.endswith("\n")


def test_write_json_keeps_key_order_and_values(tmp_path):
    data = {"steps": 400, "min_barrier": 0.061, "a": [1, 2]}
    got = _strict_loads(write_json(tmp_path / "m.json", data).read_text())
    assert list(got) == ["steps", "min_barrier", "a"] and got == data


def test_write_json_failure_keeps_the_old_file(tmp_path):
    path = tmp_path / "m.json"
    write_json(path, {"ok": 1})
    with pytest.raises(TypeError):
        write_json(path, {"bad": object()})
    assert _strict_loads(path.read_text()) == {"ok": 1}
    assert os.listdir(tmp_path) == ["m.json"]


def test_save_figure_writes_a_png(tmp_path):
    fig = Figure()
    fig.add_subplot().plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "f" / "plot.png")
    data = path.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 1000
    assert os.listdir(tmp_path / "f") == ["plot.png"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_new_files_get_the_usual_permissions(tmp_path):
    path = write_json(tmp_path / "metrics.json", {"a": 1})
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~_umask()


def test_overwrite_keeps_the_file_mode(tmp_path):
    path = tmp_path / "shared.csv"
    path.write_text("old")
    os.chmod(path, 0o644)
    atomic_write(path, lambda fh: fh.write("new"))
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


# --------------------------------------------------------------------------- the signing key


def _signed_folder(tmp_path):
    from visform_env.io import write_manifest

    folder = tmp_path / "f"
    folder.mkdir(exist_ok=True)
    (folder / "a.bin").write_bytes(b"data")
    write_manifest(folder, ["a.bin"], step=1)
    return folder


def test_a_key_others_can_read_is_used_with_a_warning(tmp_path, monkeypatch):
    from visform_env.io import KeyPermissionWarning, read_manifest

    key = tmp_path / "k" / "manifest.key"
    monkeypatch.setenv("VISFORM_KEY_FILE", str(key))
    folder = _signed_folder(tmp_path)
    os.chmod(key, 0o644)
    with pytest.warns(KeyPermissionWarning, match=r"mode 0644.*chmod 600"):
        read_manifest(folder)


def test_verifying_never_makes_a_key(tmp_path, monkeypatch):
    from visform_env.io import UntrustedError, read_manifest, write_manifest

    folder = tmp_path / "f"
    folder.mkdir()
    (folder / "a.bin").write_bytes(b"data")
    monkeypatch.setenv("VISFORM_KEY_FILE", str(tmp_path / "elsewhere.key"))
    write_manifest(folder, ["a.bin"])  # signed, on another account
    key = tmp_path / "home" / ".local" / "share" / "visform" / "manifest.key"
    monkeypatch.delenv("VISFORM_KEY_FILE")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_DATA_HOME", raising=False)
    with pytest.raises(UntrustedError):
        read_manifest(folder)
    assert not key.exists() and not key.parent.exists()


def test_a_key_variable_naming_a_folder_names_the_variable(tmp_path, monkeypatch):
    from visform_env.io import SigningKeyError, write_manifest

    monkeypatch.setenv("VISFORM_KEY_FILE", str(tmp_path))
    (tmp_path / "a.bin").write_bytes(b"x")
    with pytest.raises(SigningKeyError, match=r"VISFORM_KEY_FILE=.* is a folder"):
        write_manifest(tmp_path, ["a.bin"])


def test_a_full_disk_names_the_file(tmp_path, monkeypatch):
    import errno
    import tempfile

    from visform_env.io import write_manifest

    def full(fh):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left") as exc:
        atomic_write(tmp_path / "out.json", full)
    assert exc.value.filename == str(tmp_path / "out.json")
    key = tmp_path / "k" / "manifest.key"
    monkeypatch.setenv("VISFORM_KEY_FILE", str(key))

    def no_space(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tempfile, "mkstemp", no_space)
    (tmp_path / "a.bin").write_bytes(b"x")
    with pytest.raises(OSError, match="No space left") as exc:
        write_manifest(tmp_path, ["a.bin"])
    assert exc.value.filename == str(key)


def test_a_deeply_nested_manifest_is_a_clear_error(tmp_path):
    from visform_env.io import MANIFEST, ManifestError, read_manifest

    (tmp_path / MANIFEST).write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ManifestError, match="nested too deeply"):
        read_manifest(tmp_path, trust=True)


def test_verified_bytes_are_the_bytes_read_and_links_are_refused(tmp_path):
    from visform_env.io import ManifestError, verify_folder, write_manifest

    folder = _signed_folder(tmp_path)
    assert verify_folder(folder)["a.bin"] == b"data"
    (tmp_path / "elsewhere.bin").write_bytes(b"data")
    (folder / "a.bin").unlink()
    (folder / "a.bin").symlink_to(tmp_path / "elsewhere.bin")
    with pytest.raises(ManifestError, match="symbolic link"):
        verify_folder(folder)
    with pytest.raises(ManifestError, match="symbolic link"):
        write_manifest(folder, ["a.bin"])
