"""The compiler for the maths: numba's ``njit``, cached on disk.

Every equation is written once as a scalar function compiled with ``njit``; the batched kernels
(the env step, the leader tracker, the safety filter) loop over copies, followers and leaders
calling those same functions, and the numpy-facing functions (``camera.project`` and the like)
are thin loops over them too. Setting ``NUMBA_DISABLE_JIT=1`` runs everything as plain Python
(slow, but debuggable).

Compiled kernels are cached per machine. Numba keys a cache entry on the file of the function
itself, not on the functions it inlines from other files, so an edited relation could leave a
stale kernel behind; the cache therefore lives in a folder named by a hash of all the sources
that hold compiled code (unless ``NUMBA_CACHE_DIR`` is set).

A damaged cache entry (a truncated ``.nbi`` index or ``.nbc`` data file, say from a process
killed while the disk was full) would make every later process die inside numba. Loading an
entry is therefore guarded: an entry that cannot be read is removed, with a one-line notice on
stderr, and the function compiles again as on a cache miss. The guard is this project's
dispatchers' own cache class (``GuardedCache``, given to every kernel ``njit`` here builds):
numba's classes are not patched, so other numba code in the same process is left alone.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import subprocess
import sys
import time
import types
from collections.abc import Callable
from functools import partial
from pathlib import Path

_ROOT = Path(__file__).resolve().parent.parent


def source_dirs() -> tuple[Path, ...]:
    """The folders of the packages that hold compiled code: this one and the safety layer,
    which is ``visform/safety/`` in an installed visform and ``safety/`` in a checkout (never a
    foreign top-level ``safety`` beside an installed visform: docs/packaging.md)."""
    for safety in (_ROOT / "visform" / "safety", _ROOT / "safety"):
        if (safety / "filter_kernels.py").is_file():
            return (Path(__file__).resolve().parent, safety)
    return (Path(__file__).resolve().parent,)  # pragma: no cover - a partial install


def kernel_sources(dirs: tuple[Path, ...] | None = None) -> list[Path]:
    """The modules that define compiled kernels (they use this module's ``njit``)."""
    return [
        path
        for folder in (dirs if dirs is not None else source_dirs())
        for path in sorted(folder.glob("*.py"))
        if path.name != "jit.py" and "njit" in path.read_text(encoding="utf-8")
    ]


def _cache_dir() -> str:
    digest = hashlib.sha256()
    for folder in source_dirs():
        for path in sorted(folder.glob("*.py")):
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return str(base / "visform" / "numba" / digest.hexdigest()[:16])


def uncached(cache_dir: Path, sources: list[Path]) -> list[Path]:
    """The folders of ``sources`` (kernel modules) of which no compiled kernel is in
    ``cache_dir``: the first call of their kernels compiles.

    Numba files a module's kernels under a subfolder named by the module's own folder
    (``<folder>_<sha1 of its absolute path>``, ``UserProvidedCacheLocator``), so two installs
    of the same sources share ``cache_dir`` (it is keyed by their digest) but not their
    kernels: a folder holding another install's kernels is no help to this one. A folder
    counts as cached when an index of a kernel of one of its modules is at least as new as
    that module (numba drops an index whose source stamp has changed)."""
    from numba.core.caching import UserProvidedCacheLocator

    fresh: dict[Path, bool] = {}
    for path in sources:
        sub = Path(cache_dir) / UserProvidedCacheLocator.get_suitable_cache_subpath(str(path))
        ok = any(i.stat().st_mtime >= path.stat().st_mtime
                 for i in sub.glob(f"{path.stem}.*.nbi"))  # fmt: skip
        fresh[path.parent] = fresh.get(path.parent, False) or ok
    return [folder for folder, ok in fresh.items() if not ok]


if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = _cache_dir()

from visform_env.logs import get_logger  # noqa: E402

_log = get_logger(__name__)

import numba  # noqa: E402  (reads NUMBA_CACHE_DIR on import)
from numba.core import caching as _caching  # noqa: E402
from numba.core import cgutils  # noqa: E402
from numba.core import event as _event  # noqa: E402
from numba.core import types as nbtypes  # noqa: E402
from numba.core.dispatcher import Dispatcher as _Dispatcher  # noqa: E402
from numba.extending import intrinsic  # noqa: E402
from numba.np.arrayobj import make_array  # noqa: E402

#: the folder numba caches compiled kernels in
CACHE_DIR = Path(os.environ["NUMBA_CACHE_DIR"])
#: a package of THIS install (visform_env, the safety layer) has no compiled kernel on disk
#: (``uncached``; another install's kernels in the same folder do not count): its first
#: kernel calls compile, and the first compile says so
COLD_CACHE = bool(uncached(CACHE_DIR, kernel_sources()))
#: CPU seconds a first run spends compiling, as announced on a cold cache: the single env
#: behind the shield took its first step from an empty cache after 28.6 s of CPU time on 2
#: cores (86.9 s of wall time compiling under a load average of 9; earlier quiet runs: 24.8
#: and 28.6 s to the first step); ``visform bench``'s ``compile`` measures it per run
FIRST_RUN_COMPILE_S = 30


#: kernels being compiled ahead in a second process (``compile_ahead``): name -> process
_AHEAD: dict[str, subprocess.Popen] = {}
#: set in the second process itself (and by a user who wants no second process): compile
#: nothing ahead
NO_AHEAD_ENV = "VISFORM_NO_COMPILE_AHEAD"


def compile_ahead(name: str, code: str) -> bool:
    """On a cold cache (``COLD_CACHE``), run the Python ``code`` in a second process that
    compiles kernels into the shared disk cache while this one goes on with others: the first
    run of a fresh install then compiles on two cores. The process this one waits for with
    ``await_ahead(name)`` before its first call of those kernels, which then load from the
    disk cache instead of compiling again. Returns whether a process was started (not on a
    warm cache, a single core, without the JIT, or with ``VISFORM_NO_COMPILE_AHEAD`` set).
    Each numba cache file is written to a temporary file and renamed (numba's own
    ``_open_for_write``), so two processes filling one cache never leave a torn entry."""
    if (not COLD_CACHE or name in _AHEAD or numba.config.DISABLE_JIT or NO_AHEAD_ENV in os.environ
            or (os.cpu_count() or 1) < 2):  # fmt: skip
        return False
    env = {**os.environ, "NUMBA_CACHE_DIR": str(CACHE_DIR), NO_AHEAD_ENV: "1",
           "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}  # the same modules
    _AHEAD[name] = subprocess.Popen([sys.executable, "-c", code], env=env,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    atexit.register(_end_ahead, name)  # a command that never needed them: stop the compile
    return True


#: the longest ``await_ahead`` waits (the filter's compile took 13 s quiet, 100 s at a load of
#: 15 on 2 cores): a second process that hangs is stopped, and this one compiles for itself
AHEAD_TIMEOUT_S = 900.0


def await_ahead(name: str) -> None:
    """Wait for the process ``compile_ahead(name)`` started, if it runs (a no-op otherwise),
    at most ``AHEAD_TIMEOUT_S``; whatever it did not cache, this process's first call then
    compiles as on any cache miss."""
    proc = _AHEAD.pop(name, None)
    if proc is not None:
        try:
            proc.wait(timeout=AHEAD_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            _log.warning("visform: the kernels compiling ahead (%s) took over %.0f s; compiling "
                         "them here", name, AHEAD_TIMEOUT_S)  # fmt: skip
            proc.kill()
            proc.wait()


def _end_ahead(name: str) -> None:
    proc = _AHEAD.pop(name, None)
    if proc is not None and proc.poll() is None:
        proc.terminate()
        proc.wait()


#: the modules of this project's kernels (an installed visform's and a checkout's names)
_OWN_MODULES = ("visform_env.", "visform.safety.", "safety.")


def own_kernel(dispatcher) -> bool:
    """Whether a numba dispatcher is one of this project's kernels (not another numba user's)."""
    module = getattr(getattr(dispatcher, "py_func", None), "__module__", "") or ""
    return module.startswith(_OWN_MODULES)


class CompileWatch(_event.Listener):
    """Times numba's compilations (cache misses only: a kernel loaded from the disk cache is
    no ``numba:compile`` event) and says so on stderr before the first compile of one of this
    project's kernels in the process, instead of leaving a progress bar at 0 for a minute: on
    a cold cache (``announce``, ``COLD_CACHE``) as the first run's compile, otherwise naming
    the kernel (a cache that holds some of this install's kernels but not that one: the first
    batched run after single envs, say)."""

    def __init__(self, announce: bool):
        self.announce = announce
        self.noticed = False
        self.log: list[tuple[str, float]] = []  # (kernel, seconds), outermost compiles only
        self._depth, self._t0 = 0, 0.0

    def on_start(self, event) -> None:
        if self._depth == 0:
            dispatcher = event.data["dispatcher"]
            if not self.noticed and own_kernel(dispatcher):
                self.noticed = True
                if self.announce:
                    _log.warning("visform: compiling kernels (first run only, about %d s of "
                                 "CPU time; cached in %s)", FIRST_RUN_COMPILE_S,
                                 CACHE_DIR)  # fmt: skip
                else:
                    _log.warning("visform: compiling kernels not yet in the cache (%s first; "
                                 "seconds each, once; cached in %s)",
                                 getattr(dispatcher, "__qualname__", "?"), CACHE_DIR)  # fmt: skip
            self._t0 = time.perf_counter()
        self._depth += 1

    def on_end(self, event) -> None:
        self._depth -= 1
        if self._depth == 0:
            name = getattr(event.data["dispatcher"], "__qualname__", "?")
            self.log.append((name, time.perf_counter() - self._t0))

    @property
    def seconds(self) -> float:
        """Time spent compiling in this process so far."""
        return sum(t for _, t in self.log)


COMPILES = CompileWatch(announce=COLD_CACHE)
_event.register("numba:compile", COMPILES)

#: the TBB library of the ``tbb`` wheel, by platform (the wheel ships it as a plain file)
_TBB_LIBRARY = {"linux": "libtbb.so.12", "darwin": "libtbb.12.dylib"}


def load_tbb() -> str | None:
    """Load the ``tbb`` wheel's library so that numba can use TBB threads; its path, or None.

    pip installs ``libtbb.so.12`` into the environment's ``lib/`` folder, which the dynamic
    linker searches for a system Python but not in a virtual environment: there numba reports
    TBB unavailable ("libtbb.so.12: cannot open shared object file") and falls back to
    workqueue. Loaded here by path with ``RTLD_GLOBAL``, numba's TBB extension then finds it by
    its soname."""
    import ctypes
    import sys
    from importlib.metadata import PackageNotFoundError, distribution

    name = next((v for k, v in _TBB_LIBRARY.items() if sys.platform.startswith(k)), None)
    if name is None:
        return None
    try:
        dist = distribution("tbb")
    except PackageNotFoundError:
        return None
    for f in dist.files or ():
        if f.name == name:
            path = Path(dist.locate_file(f)).resolve()
            if path.is_file():
                ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
                return str(path)
    return None


# Threads: TBB, else numba's own workqueue; never OpenMP by default: with another busy process
# on the machine (a second benchmark job, a training run) OpenMP's spinning threads made a
# parallel kernel 20x slower here, while TBB and workqueue lost nothing. TBB first because it is
# thread-safe: two Python threads launching parallel kernels at once abort the whole process
# under workqueue ("Nested parallel kernel launch detected"), and the kernels release the GIL.
_LAYER = os.environ.get("NUMBA_THREADING_LAYER", "default").lower()
#: the TBB library loaded at import (None: not installed, or another layer was asked for)
TBB_LIBRARY = load_tbb() if _LAYER in ("default", "tbb", "safe", "threadsafe") else None
if "NUMBA_THREADING_LAYER" not in os.environ and "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["tbb", "workqueue", "omp"]


def _discard(path: str, error: BaseException) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
    _log.warning("visform: removed a damaged numba cache file %s (%s: %s); compiling again",
                 path, type(error).__name__, error)  # fmt: skip


class _GuardedCacheFile(_caching.IndexDataCacheFile):
    """numba's index and data files of one function, a file that cannot be read a cache miss
    (see the module notes)."""

    def _load_index(self):
        try:
            return super()._load_index()
        except Exception as e:  # unpickling a damaged file raises many kinds
            _discard(self._index_path, e)
            return {}

    def _load_data(self, name):
        try:
            return super()._load_data(name)
        except OSError:  # a vanished file: numba treats it as a miss itself
            raise
        except Exception as e:
            _discard(self._data_path(name), e)
            return None


class GuardedCache(_caching.FunctionCache):
    """numba's disk cache of one of this project's kernels, a damaged entry a cache miss. Only
    the dispatchers this module's ``njit`` builds use it: numba's own classes are left as they
    are, so another numba user in the process caches (and fails) as numba does."""

    def __init__(self, py_func):
        super().__init__(py_func)
        old = self._cache_file
        self._cache_file = _GuardedCacheFile(old._cache_path, self._impl.filename_base,
                                             old._source_stamp)  # fmt: skip

    def load_overload(self, sig, target_context):
        try:
            return super().load_overload(sig, target_context)
        except Exception as e:  # read, but not rebuilt: drop the function's index
            _discard(self._cache_file._index_path, e)
            return None


#: compile once per machine and source version, release the GIL, strict IEEE maths; a float
#: division by zero gives inf or NaN as in numpy (``error_model="numpy"``) instead of raising
#: ZeroDivisionError out of a kernel: the model numba compiles ``parallel=True`` loops with,
#: so a kernel's serial and parallel paths are the same code, and the serial one drops a zero
#: test before every division (a third of the shield's per-follower time at B = 4096)
NJIT_OPTIONS = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}


def _guarded(dispatcher):
    """``dispatcher`` with its disk cache replaced by a ``GuardedCache`` (numba gives a
    ``cache=True`` dispatcher a plain ``FunctionCache``; with ``NUMBA_DISABLE_JIT`` there is
    no dispatcher, only the function)."""
    if isinstance(dispatcher, _Dispatcher) and isinstance(dispatcher._cache,
                                                          _caching.FunctionCache):  # fmt: skip
        dispatcher._cache = GuardedCache(dispatcher.py_func)
    return dispatcher


def njit(fn: Callable | None = None, /, **options):
    """numba's ``njit`` with ``NJIT_OPTIONS`` (``options`` on top) and this project's guarded
    disk cache (``GuardedCache``): ``@njit``, ``njit(fn)``, ``njit(parallel=True)(fn)``."""
    opts = {**NJIT_OPTIONS, **options}
    if fn is None:
        return lambda f: _guarded(numba.njit(f, **opts))
    return _guarded(numba.njit(fn, **opts))


prange = numba.prange


@intrinsic
def borrowed(typingctx, array):
    """``array`` as a borrowed reference: the same data, shape and strides with numba's
    reference-counted owner (the meminfo) left out, so that copying it counts nothing.

    Inside a kernel every copy of an array (each argument of an inlined helper, each call)
    takes and releases a reference, an atomic add on a count the array's other copies share:
    in the safety filter's serial path these were a third of the time per follower, while
    the same step inside a parallel loop paid nothing (numba hands a parallel loop's body
    its arrays without owners). Only for an array some caller owns for the whole call (a
    kernel's argument): a borrowed array must not be returned or kept."""
    if not isinstance(array, nbtypes.Array):
        raise numba.errors.TypingError(f"borrowed takes an array, not {array}")

    def codegen(context, builder, sig, args):
        view = make_array(sig.args[0])(context, builder, args[0])
        view.meminfo = cgutils.get_null_value(view.meminfo.type)
        return view._getvalue()

    return array(array), codegen


if numba.config.DISABLE_JIT:  # plain Python has no reference counts to drop (nor intrinsics)

    def borrowed(array):  # noqa: F811
        return array


#: Below this many items a kernel runs in one chunk, in the calling thread (``chunked``): waking
#: the other threads costs more. Measured on 2 cores (``visform bench``'s crossover figures):
#: the filter kernel breaks even with 2 chunks at about 256 followers.
PARALLEL_MIN = 256


def chunk_count(n: int) -> int:
    """How many chunks a ``parallel=True`` kernel splits ``n`` independent items into (passed
    in from Python: a kernel that asked numba itself could not be cached)."""
    if n < PARALLEL_MIN:
        return 1
    return min(n, 8 * numba.get_num_threads())


def variant(fn: Callable, suffix: str, **names) -> types.FunctionType:
    """A copy of the Python function ``fn`` (or of a compiled one's ``py_func``) named
    ``fn.__name__ + suffix`` whose global ``names`` are replaced (compile it with ``njit``):
    one source, compiled into kernels that differ only in the functions they call. A distinct
    name because numba keys its disk cache on the qualified name: two compilations of one
    source would otherwise overwrite each other. (The globals are copied when the variant is
    made: make it after every name it uses is defined.)"""
    fn = getattr(fn, "py_func", fn)  # a dispatcher, or with NUMBA_DISABLE_JIT the function
    glb = {**fn.__globals__, **names} if names else fn.__globals__
    twin = types.FunctionType(fn.__code__, glb, fn.__name__ + suffix, fn.__defaults__,
                              fn.__closure__)  # fmt: skip
    twin.__qualname__ = fn.__qualname__ + suffix
    twin.__module__, twin.__doc__ = fn.__module__, fn.__doc__
    return twin


class ChunkedKernel:
    """A kernel compiled twice from one source: ``parallel`` (its ``prange`` over chunks on the
    thread pool) and ``serial`` (``prange`` as ``range``, in the calling thread). A call whose
    last argument, the chunk count, is 1 runs the serial one: even a one-chunk parallel launch
    goes through the pool, and a single env's tiny kernels then cost what waking an idle core
    costs (4x between an idle and a busy machine here), not what their maths costs.

    With ``span`` (a compiled ``span(lo, hi, *args)`` running items ``lo..hi-1`` of the
    kernel's arguments ``args``, the chunk count left out), the parallel kernel is a loop of
    ``span`` calls over the chunks and the serial path is ``span(0, n, *args)`` itself, ``n``
    the first argument's length: the heavy body is compiled once, in ``span``, and the single
    env never compiles a second copy of it (nor the parallel kernel, until a batch of
    ``PARALLEL_MIN`` items or more is seen: numba compiles on first call)."""

    def __init__(self, fn: types.FunctionType, span=None):
        self.py_func, self.span = fn, span
        self.parallel = njit(parallel=True)(fn)
        if span is not None:
            self.serial = lambda *args: span(0, args[0].shape[0], *args[:-1])
        else:
            self.serial = njit(variant(fn, "_serial"))
        self.__doc__, self.__name__ = fn.__doc__, fn.__name__

    def __call__(self, *args):
        return (self.serial if args[-1] == 1 else self.parallel)(*args)


def chunked(fn: types.FunctionType | None = None, *, span=None):
    """``njit(parallel=True)`` for a kernel whose last argument is its chunk count
    (``chunk_count``), with a serial path for one chunk (``ChunkedKernel``; ``span``: its
    compiled body over a range of items). ``@chunked`` or ``@chunked(span=...)``."""
    if fn is None:
        return partial(ChunkedKernel, span=span)
    return ChunkedKernel(fn, span)
