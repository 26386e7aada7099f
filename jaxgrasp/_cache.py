"""JAX's persistent compilation cache and the stored programs, in a versioned folder of the
user's cache that only the user can write.

A PGR search compiles for seconds and runs for milliseconds on small grasps, so a process
that starts fresh (the ``jaxgrasp`` command, a script) spends most of its time compiling
programs an earlier process already compiled. JAX can keep compiled programs on disk
(``jax_compilation_cache_dir``); its cache key already covers the program, the jaxlib
version, the platform and the ``XLA_FLAGS`` (jaxgrasp's CPU flags among them), so a hit is
always the program this process would compile. The folder is still keyed by the jaxgrasp,
jax and jaxlib versions so that an upgrade starts a new folder instead of reading and
growing an old one, and the old folder can simply be deleted.

The library configures nothing on import: ``enable_compilation_cache()`` is one opt-in
call (the ``jaxgrasp`` command makes it for its own process). ``JAXGRASP_CACHE_DIR``
relocates the cache, or disables it with ``off``, ``0`` or an empty value.

JAX's cache still traces and lowers every program before it looks it up: for the search
programs that is most of a second process's time (the exact search of the demo traces for
about 2 s and loads in 0.5 s). So the measures' entry programs are also stored whole, as
the compiled executables (``jax.experimental.serialize_executable``), in the subfolder
``programs`` of the same folder (:func:`stored_program`). Their key (:func:`environment_key`,
computed on every call) covers what the executable depends on: the function, its static
arguments, the shapes, dtypes and pytree structure of its inputs, the jaxgrasp source files
(a changed file never reuses an old program), the jax configuration that changes programs
(the dtype mode among it, thread-local settings included), ``XLA_FLAGS``, the devices (their
kind and count) and the host's CPU.

Trust: a stored program is a pickle and a JAX cache entry is machine code, so reading
either runs whatever wrote it. Nothing is read from (or written to) a folder that anyone but
the user could have written: before it is used, the cache root and every folder below it
down to the file, and the file itself, must belong to this process's user and not be
writable by group or others (:func:`trust_problem`). Otherwise the folder is not used (a
stored program is compiled as if absent, JAX's cache is not pointed there) and one message
on stderr names the folder and the fix. Folders are created with mode 0700, files 0600.

Writes: a stored program is written to a temporary file of the same folder and renamed
over its name (a reader sees the whole file or none), under an exclusive ``fcntl`` lock of
the folder, so that two processes storing the same program (pytest-xdist workers,
``jax.distributed`` processes) never interleave. A file that fails to load (damaged) is
replaced, in the same call, by a program compiled afresh (:func:`stored_program`).

Size: the files under the cache root's versioned folders (stored programs and JAX's
entries, of every version) are kept under ``JAXGRASP_CACHE_MAX_BYTES`` (default 2 GiB),
the least recently used removed first (:func:`evict`) when the cache is enabled and after
each stored program is written; loading a stored program marks it used.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import hashlib
import os
import pathlib
import pickle
import platform
import re
import secrets
import shutil
import stat
import sys
import time
import warnings

import numpy as np

from jaxgrasp._io import atomic_path

try:
    import fcntl
except ImportError:  # not POSIX: writes stay atomic (rename), without the lock
    fcntl = None

ENV_VAR = "JAXGRASP_CACHE_DIR"
MAX_BYTES_VAR = "JAXGRASP_CACHE_MAX_BYTES"
#: default cap on the files under the cache root (all versions, JAX's entries included)
DEFAULT_MAX_BYTES = 2 * 1024**3
_OFF = ("", "0", "off", "false", "no", "none")
_UNITS = {"": 1, "b": 1, "k": 1024, "kb": 1024, "kib": 1024, "m": 1024**2, "mb": 1024**2,
          "mib": 1024**2, "g": 1024**3, "gb": 1024**3, "gib": 1024**3, "t": 1024**4,
          "tb": 1024**4, "tib": 1024**4}
# the versioned folders under a cache root (version_key's names): the only folders that
# eviction and `jaxgrasp cache clear` touch, so that a root set to a folder with other
# files in it (a home folder by mistake) loses nothing else
_VERSION_DIR = re.compile(r"^jaxgrasp-.+_jax-.+_jaxlib-.+$")
_PROGRAMS = "programs"
_SUFFIX = ".pkl"
_LOCK = ".lock"
# a temporary file older than this was left by a killed process: eviction removes it
_STALE_TEMP_S = 3600.0
# JAX's monitoring events: one per program it needs (compiled or read from the persistent
# cache), and one per program read from the persistent cache
_PROGRAM_EVENT = "/jax/core/compile/backend_compile_duration"
_HIT_EVENT = "/jax/compilation_cache/cache_hits"
# ours: a program read whole from the stored programs (nothing traced, lowered or compiled)
_STORED_EVENT = "/jaxgrasp/stored_program_loaded"


@dataclasses.dataclass(frozen=True)
class ProgramStore:
    """Where this process keeps its stored programs (set by enable_compilation_cache)."""

    root: pathlib.Path  # the cache root: the trust check starts here
    programs: pathlib.Path  # root / version_key / "programs"
    max_bytes: int


_store: ProgramStore | None = None
# the stored programs loaded in this process, the least recently used first
_loaded: collections.OrderedDict = collections.OrderedDict()
#: stored programs kept loaded in a process, the least recently used dropped first (each
#: holds its compiled code: a long process that meets many shapes stays bounded)
MAX_LOADED = 64
# folders already named on stderr as untrusted (one message per folder and process)
_told: set = set()


def version_key(jaxgrasp_version: str, jax_version: str, jaxlib_version: str) -> str:
    """Return the name of the cache's subfolder for these versions (a new version of any of
    the three never shares a folder with an old one)."""
    return f"jaxgrasp-{jaxgrasp_version}_jax-{jax_version}_jaxlib-{jaxlib_version}"


def installed_versions() -> tuple[str, str, str]:
    """Return the (jaxgrasp, jax, jaxlib) versions of this process."""
    import jax
    import jaxlib

    from jaxgrasp import __version__

    return __version__, jax.__version__, jaxlib.__version__


def cache_root(environ=None) -> pathlib.Path | None:
    """Return the folder that holds the versioned caches, None when disabled.

    ``$JAXGRASP_CACHE_DIR`` if set (None for ``off`` / ``0`` / empty), else
    ``$XDG_CACHE_HOME/jaxgrasp``, else ``~/.cache/jaxgrasp``.
    """
    env = os.environ if environ is None else environ
    if ENV_VAR in env:
        value = env[ENV_VAR].strip()
        if value.lower() in _OFF:
            return None
        return pathlib.Path(value).expanduser()
    xdg = env.get("XDG_CACHE_HOME", "").strip()
    # the XDG spec asks to ignore a relative XDG_CACHE_HOME
    base = pathlib.Path(xdg) if xdg and os.path.isabs(xdg) else pathlib.Path.home() / ".cache"
    return base / "jaxgrasp"


def cache_directory(path=None, environ=None) -> pathlib.Path | None:
    """Return the folder :func:`enable_compilation_cache` would use, None when disabled.

    Args:
      path: the root folder (default :func:`cache_root`); an explicit path is used even
        when the environment variable disables the cache.
      environ: the environment to read (default ``os.environ``).

    Returns:
      ``root / version_key(...)`` of the installed versions, or None.
    """
    root = pathlib.Path(path).expanduser() if path is not None else cache_root(environ)
    if root is None:
        return None
    return root / version_key(*installed_versions())


def max_bytes(environ=None) -> int:
    """Return the cap on the cache's size, in bytes: ``$JAXGRASP_CACHE_MAX_BYTES``, else 2 GiB.

    Args:
      environ: the environment to read (default ``os.environ``).

    Returns:
      A positive number of bytes. The value is an integer number of bytes, optionally with a
      unit (``500MiB``, ``2GiB``, ``2G``; units are powers of 1024).

    Raises:
      ValueError: the value is not a positive size.
    """
    env = os.environ if environ is None else environ
    text = env.get(MAX_BYTES_VAR, "").strip()
    if not text:
        return DEFAULT_MAX_BYTES
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([A-Za-z]*)", text)
    unit = _UNITS.get(m.group(2).lower()) if m else None
    size = int(float(m.group(1)) * unit) if unit is not None else 0
    if size <= 0:
        raise ValueError(
            f"{MAX_BYTES_VAR}: expected a positive size in bytes, such as 2147483648, 500MiB "
            f"or 2GiB, got {text!r} (to switch the cache off, set {ENV_VAR}=off)")
    return size


@dataclasses.dataclass(frozen=True)
class Untrusted:
    """Why a cache folder or file is not used.

    Attributes:
      path: the folder or file that fails the check.
      reason: what is wrong with it, in words.
      fix: what the user can do.
    """

    path: pathlib.Path
    reason: str
    fix: str


def _stat_problem(st: os.stat_result, path) -> Untrusted | None:
    """Whether ``st`` (of ``path``) belongs to this user and no one else can write it."""
    uid = os.geteuid()
    if st.st_uid != uid:
        return Untrusted(pathlib.Path(path), f"it belongs to uid {st.st_uid}, not to this "
                         f"user (uid {uid})", f"set {ENV_VAR} to a folder of your own")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        who = " and ".join(w for w, bit in (("group", stat.S_IWGRP), ("others", stat.S_IWOTH))
                           if st.st_mode & bit)
        return Untrusted(pathlib.Path(path), f"it is writable by {who} (mode "
                         f"{stat.S_IMODE(st.st_mode):04o})",
                         f"`chmod go-w {path}` if you trust its contents, else `jaxgrasp "
                         f"cache clear` and `chmod 700 {path}`; or set {ENV_VAR} to a folder "
                         "only you can write")
    return None


def trust_problem(path, root) -> Untrusted | None:
    """Return why ``path`` must not be trusted, None when it may be.

    ``root`` and every folder below it down to ``path`` (``path`` included) must belong to
    this process's user and not be writable by group or others: then no one else can have
    written or replaced anything there. Symbolic links are followed (the folder they lead to
    is the one checked). Without POSIX user ids (Windows) everything is trusted.

    Args:
      path: a folder or file at or below ``root``.
      root: the cache root (``JAXGRASP_CACHE_DIR`` or the default).

    Returns:
      The first failing folder or file, with the reason and the fix, or None.

    Raises:
      FileNotFoundError: a folder or ``path`` does not exist.
    """
    if not hasattr(os, "geteuid"):
        return None
    root, path = pathlib.Path(root), pathlib.Path(path)
    here = root
    for part in (None, *path.relative_to(root).parts):
        here = here if part is None else here / part
        problem = _stat_problem(os.stat(here), here)
        if problem is not None:
            return problem
    return None


def _tell_untrusted(problem: Untrusted) -> None:
    """Say once per folder on stderr that the cache there is not used, and how to fix it
    (a file's problem counts for its folder: one message for a folder of planted files)."""
    folder = problem.path if problem.path.is_dir() else problem.path.parent
    if folder in _told:
        return
    _told.add(folder)
    print(f"jaxgrasp: compilation cache: not using {problem.path}: {problem.reason}, so what "
          "is stored there may have been written by someone else. Nothing is read from it or "
          f"written to it; programs are compiled in this process. Fix: {problem.fix}.",
          file=sys.stderr, flush=True)


def _make_private_dirs(root: pathlib.Path, folder: pathlib.Path) -> None:
    """Create ``root`` and the folders below it down to ``folder`` with mode 0700 (those
    above ``root`` get the default mode, as ``mkdir -p`` gives)."""
    root.parent.mkdir(parents=True, exist_ok=True)
    here = root
    for part in (None, *folder.relative_to(root).parts):
        here = here if part is None else here / part
        here.mkdir(mode=0o700, exist_ok=True)


def enable_compilation_cache(path=None) -> pathlib.Path | None:
    """Keep jaxgrasp's compiled programs on disk, so that a later process skips compiling them.

    Points JAX's persistent compilation cache (``jax_compilation_cache_dir``) at a folder
    keyed by the jaxgrasp, jax and jaxlib versions (see :func:`cache_directory`) and caches
    every program whatever its compile time and size. The measures' programs (on one device
    or several) are also stored whole in its subfolder ``programs`` (:func:`stored_program`),
    so that a later process does not even trace them. Call it once, early, before the first
    computation; a later call with another folder moves the cache there. Process-wide: it
    changes ``jax.config`` for every JAX program of this process.

    The folders are created private to the user (mode 0700). A folder that is not (the root
    or one below it belongs to another user, or group or others can write it:
    :func:`trust_problem`) is not used at all, and a message on stderr says why and how to
    fix it. The cache is then trimmed to ``$JAXGRASP_CACHE_MAX_BYTES`` (:func:`evict`).

    Args:
      path: root folder of the cache (default ``$JAXGRASP_CACHE_DIR``, else
        ``$XDG_CACHE_HOME/jaxgrasp``, else ``~/.cache/jaxgrasp``).

    Returns:
      The folder in use, or None when ``JAXGRASP_CACHE_DIR`` is ``off`` / ``0`` / empty, the
      folder cannot be created (a warning says why) or is not trusted (a message on stderr
      says why); then nothing is changed.

    Raises:
      ValueError: ``$JAXGRASP_CACHE_MAX_BYTES`` is not a positive size.

    Example:
      >>> import jaxgrasp
      >>> jaxgrasp.enable_compilation_cache()                 # doctest: +SKIP
      PosixPath('/home/me/.cache/jaxgrasp/jaxgrasp-0.1.0_jax-0.10.2_jaxlib-0.10.2')
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    root = pathlib.Path(path).expanduser() if path is not None else cache_root()
    if root is None:
        return None
    limit = max_bytes()
    folder = root / version_key(*installed_versions())
    programs = folder / _PROGRAMS
    try:
        _make_private_dirs(root, programs)
        problem = trust_problem(programs, root)
    except OSError as err:
        warnings.warn(f"compilation cache: cannot create {folder} ({err}); compiling "
                      f"without a cache (set {ENV_VAR} to another folder, or to 'off')",
                      RuntimeWarning, stacklevel=2)
        return None
    if problem is not None:
        _tell_untrusted(problem)
        return None
    store = ProgramStore(root, programs, limit)
    with contextlib.suppress(OSError), _locked(store):
        evict(root, limit)
    if jax.config.jax_compilation_cache_dir != str(folder):
        # JAX opens its cache once, at the first compilation: forget an open one so that
        # the next compilation opens this folder
        compilation_cache.reset_cache()
        jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_enable_compilation_cache", True)
    # every program: JAX's default keeps only those that compiled for 1 s or more, but the
    # many small ones of eager code (a hand's kinematics, the measures' preparation) add up
    # and read back faster than they compile (the four reference grasps built eagerly: 3.6
    # -> 2.3 s of CPU time)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    global _store
    _store = store
    return folder


def release_stored_programs() -> None:
    """Forget the stored programs loaded by this process (the files stay)."""
    _loaded.clear()


@functools.cache
def _constant_key() -> str:
    """The part of :func:`environment_key` fixed for the life of a process: the versions,
    the jaxgrasp source files (hashed once: the code a process runs is the code it
    imported, whatever happens to the files later), the machine and its CPU."""
    here = pathlib.Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(here.rglob("*.py")):
        h.update(f.relative_to(here).as_posix().encode())
        h.update(f.read_bytes())
    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = "".join(sorted({ln for ln in f if ln.startswith(("model name", "flags"))}))
    except OSError:
        pass
    return repr((installed_versions(), np.__version__, h.hexdigest(), platform.machine(),
                 hashlib.sha256(cpu.encode()).hexdigest()))


# (the state environment_key last saw, its digest): reused only while that state is equal
_last_environment: tuple | None = None
# the jax settings, besides its trace context, that JAX reads when it builds a program's
# compile options (jax 0.10.2's compiler.get_compile_options), and the dtype mode (also in
# the trace context, kept should this jax lack one)
_COMPILE_SETTINGS = ("jax_disable_most_optimizations", "jax_optimization_level",
                     "jax_memory_fitting_level", "jax_exec_time_optimization_effort",
                     "jax_memory_fitting_effort", "jax_compiler_enable_remat_pass",
                     "jax_compilation_cache_expect_pgle", "jax_enable_x64")
# the file names of the (function, structure, signature, static arguments, environment)
# seen in this process: the name's text and hash cost more than its lookup
_names: dict = {}


def _trace_context() -> tuple:
    """JAX's settings that change traced programs, thread-local ones included: the key of
    its own jit cache (``jax._src.config.trace_context``), or () if this jax lacks it."""
    try:
        from jax._src import config
    except ImportError:
        return ()
    fn = getattr(config, "trace_context", None)
    return tuple(fn()) if fn is not None else ()


@functools.cache
def _setting_readers() -> tuple:
    """One function per name of ``_COMPILE_SETTINGS`` that this jax knows, reading its
    current value (a state as an attribute, a flag through ``jax.config.read``)."""
    import jax

    readers = []
    for name in _COMPILE_SETTINGS:
        for read in (functools.partial(getattr, jax.config, name),
                     functools.partial(jax.config.read, name)):
            try:
                read()
            except (AttributeError, KeyError):
                continue
            readers.append(read)
            break
    return tuple(readers)


def environment_key() -> str:
    """Return a digest of what a compiled program depends on besides its function and inputs.

    Read on every call: the jax settings that change programs (JAX's trace context, the key
    of its own jit cache, with the dtype mode and the thread-local settings, and the
    settings JAX builds compile options from: ``_COMPILE_SETTINGS``), ``XLA_FLAGS``, and
    the local devices (their count, platform and kind); with the part fixed for the process
    (versions, jaxgrasp sources, CPU: ``_constant_key``). What changes JAX's own caches'
    programs changes this key. The digest itself is recomputed only when that state differs
    from the previous call's; reading the state costs a few microseconds (measured in the
    README's Compilation cache section).

    Returns:
      A hex digest.
    """
    import jax

    global _last_environment
    state = (_trace_context(), tuple(read() for read in _setting_readers()),
             os.environ.get("XLA_FLAGS", ""), tuple(jax.local_devices()))
    last = _last_environment
    if last is not None and last[0] == state:
        return last[1]
    devices = [(d.platform, d.device_kind) for d in state[3]]
    digest = hashlib.sha256(repr((_constant_key(), _stable_repr(state[:3]), devices))
                            .encode()).hexdigest()
    _last_environment = (state, digest)
    return digest


def _stable_repr(value, depth: int = 0) -> str:
    """``repr(value)`` the same in every process: an object shown by its address (``<X
    object at 0x...>``, such as JAX's axis environment in its trace context) is shown by
    its type and the values of its attributes instead."""
    text = repr(value)
    if " at 0x" not in text:
        return text
    if isinstance(value, (tuple, list)):
        return "(" + ", ".join(_stable_repr(v, depth) for v in value) + ")"
    names = [n for c in type(value).__mro__ for n in getattr(c, "__slots__", ())
             if n not in ("__weakref__", "__dict__")] + sorted(getattr(value, "__dict__", {}))
    inner = ("..." if depth > 3 else
             ", ".join(f"{n}={_stable_repr(getattr(value, n, None), depth + 1)}" for n in names))
    return f"{type(value).__module__}.{type(value).__qualname__}({inner})"


def _program_key(fn, args, static) -> str | None:
    """The stored program's file name, None when ``args`` cannot use a stored program
    (traced; or, for a program on one device, placed anywhere but on the first local
    device: such a call runs where its inputs are)."""
    import jax

    leaves, tree = jax.tree_util.tree_flatten(args)
    one_device = int(static.get("n_dev", 1)) == 1
    first = {jax.local_devices()[0]}
    sig = []
    for x in leaves:
        if isinstance(x, jax.core.Tracer):
            return None
        if isinstance(x, jax.Array):
            if one_device and x.sharding.device_set != first:
                return None
            sig.append((x.shape, x.dtype, bool(x.weak_type)))
        else:
            a = np.asarray(x)
            sig.append((a.shape, a.dtype, not isinstance(x, (np.ndarray, np.generic))))
    seen = (fn, tree, tuple(sig), tuple(sorted(static.items())), environment_key())
    name = _names.get(seen)
    if name is None:
        key = repr((fn.__module__, fn.__qualname__, seen[3], str(tree),
                    [(shape, dtype.str, weak) for shape, dtype, weak in sig], seen[4]))
        stem = re.sub(r"[^A-Za-z0-9]+", "_", fn.__qualname__).strip("_") or "program"
        name = f"{stem}-{hashlib.sha256(key.encode()).hexdigest()[:32]}{_SUFFIX}"
        if len(_names) >= 1024:
            _names.clear()
        _names[seen] = name
    return name


def stored_program(fn, args: tuple, **static):
    """``fn(*args, **static)`` for a jitted ``fn`` whose static arguments are ``static``,
    through a stored program when :func:`enable_compilation_cache` is on.

    A program is stored the first time it is compiled (then JAX's cache has it too) and
    read back by later processes without tracing, lowering or compiling. A program that
    runs on ``n_dev`` devices (its static argument, default 1) is loaded onto the first
    ``n_dev`` local devices and its inputs are put where it takes them, wherever they were
    (committed to any device or not); the key covers the process's device count. A program
    on one device takes inputs on the first local device, committed there or not. Calls
    under a JAX transformation (traced arguments), on one device with inputs placed on
    another device than the first, or with the cache off go through ``fn`` as usual; so
    does any program that cannot be serialized.

    A stored file that fails the trust check (:func:`trust_problem`) is neither read nor
    replaced (a message on stderr says why); one that fails to load is replaced by the
    program compiled afresh in this call (not read from JAX's cache: a program read from
    there serializes without some of its functions on jaxlib 0.10.2).
    """
    store = _store
    if store is None:
        return fn(*args, **static)
    n_dev = int(static.get("n_dev", 1))
    name = _program_key(fn, args, static)
    if name is None:
        return fn(*args, **static)
    compiled = _loaded.get(name)
    if compiled is not None:
        _loaded.move_to_end(name)
    else:
        compiled, found = _read_program(store, name, f"jit({fn.__name__})", n_dev)
        if compiled is None:
            compiled, fresh = _compile(fn, args, static, afresh=found == "damaged")
            # only a program compiled here is stored: one read from JAX's cache serializes
            # without some of its functions (jaxlib 0.10.2: "Function ... not found" when the
            # stored copy runs). Any cache hit meanwhile, of any thread, counts.
            if fresh and found != "untrusted":
                _write_program(store, name, compiled, replace=found == "damaged")
        _loaded[name] = compiled
        while len(_loaded) > MAX_LOADED:
            _loaded.popitem(last=False)
    if n_dev != 1:
        import jax

        # a program on several devices takes its inputs replicated over them (a direct call
        # of ``fn`` copies them there itself; a compiled one only checks)
        args = jax.device_put(args, compiled.input_shardings[0])
    return compiled(*args)


def _compile(fn, args, static, afresh: bool):
    """``(compiled, fresh)``: ``fn`` compiled for ``args``; fresh: by XLA in this call (no
    program of any thread was read from JAX's cache meanwhile).

    Committed inputs are traced as their shapes alone, so that the program is the one
    uncommitted inputs get (the key does not tell them apart); afresh: under compiler
    options that give the same program a JAX cache key of its own (:func:`_afresh_options`).
    """
    import jax

    def abstract(x):
        if isinstance(x, jax.Array) and x.committed:
            return jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type)
        return x

    with count_compilations() as seen:
        lowered = fn.trace(*jax.tree_util.tree_map(abstract, args), **static).lower()
        compiled = lowered.compile(_afresh_options()) if afresh else lowered.compile()
    return compiled, not seen.loaded


def _afresh_options() -> dict:
    """Compiler options under which XLA compiles the same program as without them, with a
    key in JAX's cache that no earlier compilation has: the list of HLO passes to skip
    gets, after those ``XLA_FLAGS`` name, a pass name that does not exist. (JAX stores that
    compilation under its one-off key too; eviction removes it in time.)"""
    given = re.search(r"--xla_disable_hlo_passes=(\S*)", os.environ.get("XLA_FLAGS", ""))
    passes = [p for p in (given.group(1).split(",") if given else ()) if p]
    return {"xla_disable_hlo_passes": ",".join([*passes, f"jaxgrasp-{secrets.token_hex(8)}"])}


def _read_program(store: ProgramStore, name: str, fun_name: str = "", n_dev: int = 1):
    """``(compiled or None, found)``, found one of "loaded", "absent", "untrusted" (nothing
    read) and "damaged" (read, but it does not load)."""
    import jax
    import jax.monitoring as monitoring
    from jax.experimental import serialize_executable

    data = read_trusted(store.programs / name, store.root)
    if not isinstance(data, bytes):
        return None, data
    try:
        payload, in_tree, out_tree = pickle.loads(data)
        compiled = serialize_executable.deserialize_and_load(
            payload, in_tree, out_tree, execution_devices=jax.local_devices()[:n_dev])
    except Exception:  # noqa: BLE001 - damaged: compiled afresh and stored again
        return None, "damaged"
    monitoring.record_event(_STORED_EVENT, fun_name=fun_name)
    return compiled, "loaded"


def read_trusted(path, root) -> bytes | str:
    """Return the bytes of the cache file ``path``, or why they were not read.

    The folders from ``root`` down to the file's and the file itself must pass
    :func:`trust_problem` (the file is checked on the opened descriptor and never through a
    symbolic link, so that it cannot be swapped between the check and the read); a failure
    is said once on stderr. The file's access time is set to now: the least recently used
    files are evicted first (:func:`evict`).

    Args:
      path: a file at or below ``root``.
      root: the cache root.

    Returns:
      The bytes, or "absent" (no such file or folder) or "untrusted" (nothing read).
    """
    path = pathlib.Path(path)
    try:
        problem = trust_problem(path.parent, root)
        if problem is None:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        return "absent"
    except OSError:  # a symbolic link (ELOOP), or unreadable: not ours to read
        problem = Untrusted(path, "it cannot be opened as a plain file of this user",
                            "remove it, or `jaxgrasp cache clear`")
    if problem is not None:
        _tell_untrusted(problem)
        return "untrusted"
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        problem = _stat_problem(st, path) if hasattr(os, "geteuid") else None
        if problem is None and not stat.S_ISREG(st.st_mode):
            problem = Untrusted(path, "it is not a plain file", "remove it")
        if problem is not None:
            _tell_untrusted(problem)
            return "untrusted"
        data = f.read()
    with contextlib.suppress(OSError):
        os.utime(path, ns=(time.time_ns(), st.st_mtime_ns))
    return data


def _write_program(store: ProgramStore, name: str, compiled, replace: bool = False) -> None:
    """Store ``compiled`` as ``name`` unless another process stored it meanwhile (or, with
    ``replace``, in any case), then trim the cache to its cap. A program that cannot be
    serialized or written is left to JAX's cache (the next process compiles it again)."""
    from jax.experimental import serialize_executable

    try:
        blob = pickle.dumps(serialize_executable.serialize(compiled))
    except Exception:  # noqa: BLE001 - not serializable (e.g. constants): JAX's cache only
        return
    with contextlib.suppress(OSError):
        write_program_file(store, name, blob, replace=replace)


def write_program_file(store: ProgramStore, name: str, blob: bytes, replace: bool = False) -> bool:
    """Write ``blob`` as the stored program ``name`` of ``store``, whole, under the lock.

    The folders must pass :func:`trust_problem` (else nothing is written and a message is
    said once); the file is written to a temporary file of the same folder and renamed over
    ``name`` (mode 0600) while this process holds the folder's exclusive lock, so two
    processes storing one program never interleave and a reader sees a whole file or none.
    Then the cache is trimmed to ``store.max_bytes`` (:func:`evict`), the new file kept.

    Args:
      store: where the programs are kept.
      name: the file name (``_program_key``).
      blob: the serialized program.
      replace: write even if the file exists (it failed to load).

    Returns:
      Whether the file was written.
    """
    path = store.programs / name
    _make_private_dirs(store.root, store.programs)  # again, after a `jaxgrasp cache clear`
    problem = trust_problem(store.programs, store.root)
    if problem is not None:
        _tell_untrusted(problem)
        return False
    with _locked(store):
        if not replace and path.exists():
            return False  # another process stored the same program meanwhile
        with atomic_path(path, mode=0o600) as tmp:
            tmp.write_bytes(blob)
        evict(store.root, store.max_bytes, keep=(path,))
    return True


@contextlib.contextmanager
def _locked(store: ProgramStore):
    """Hold the exclusive lock of ``store``'s folder (an ``fcntl.flock`` of its lock file:
    released by the system if the process dies)."""
    if fcntl is None:
        yield
        return
    fd = os.open(store.programs / _LOCK, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0),
                 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


@dataclasses.dataclass(frozen=True)
class CacheFile:
    """One file of the cache.

    Attributes:
      path: where it is.
      size: its size in bytes.
      used_ns: its last access time (``st_atime_ns``; set on each load of a stored program).
      kind: "program" (a stored program), "jax" (a JAX cache entry or its companion file) or
        "temporary" (a write in progress, or left by a killed process).
    """

    path: pathlib.Path
    size: int
    used_ns: int
    kind: str


def cache_files(root) -> list[CacheFile]:
    """Return the files of the cache under ``root``: those of its versioned folders
    (:func:`version_key`'s names) and of their ``programs`` folders, the locks left out.
    Other files and folders under ``root`` are not the cache's and are never listed."""
    root = pathlib.Path(root)
    found = []
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        for version in os.scandir(root):
            if not (_VERSION_DIR.match(version.name) and version.is_dir(follow_symlinks=False)):
                continue
            found += _files_in(pathlib.Path(version.path), "jax")
            found += _files_in(pathlib.Path(version.path) / _PROGRAMS, "program")
    return found


def _files_in(folder: pathlib.Path, kind: str) -> list[CacheFile]:
    files = []
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        for entry in os.scandir(folder):
            if entry.name == _LOCK or not entry.is_file(follow_symlinks=False):
                continue
            with contextlib.suppress(FileNotFoundError):
                st = entry.stat(follow_symlinks=False)
                temporary = kind == "program" and entry.name.startswith(".")
                files.append(CacheFile(pathlib.Path(entry.path), st.st_size, st.st_atime_ns,
                                       "temporary" if temporary else kind))
    return files


def evict(root, limit: int, keep=()) -> list[pathlib.Path]:
    """Remove the least recently used cache files under ``root`` until the rest take at
    most ``limit`` bytes.

    Every file of :func:`cache_files` counts (stored programs and JAX's entries, of every
    version), oldest access first; files of another user are neither counted nor removed,
    a temporary file only once it is an hour old (a write in progress is never removed),
    and the files of ``keep`` never (a newest program larger than the limit stays alone).

    Args:
      root: the cache root.
      limit: the cap in bytes.
      keep: paths not to remove.

    Returns:
      The removed files, oldest first.
    """
    uid = os.geteuid() if hasattr(os, "geteuid") else None
    files = [f for f in cache_files(root) if uid is None or _owner(f.path) == uid]
    total = sum(f.size for f in files)
    keep = {pathlib.Path(p) for p in keep}
    stale = time.time_ns() - int(_STALE_TEMP_S * 1e9)
    removed = []
    for f in sorted(files, key=lambda f: (f.used_ns, str(f.path))):
        if total <= limit:
            break
        if f.path in keep or (f.kind == "temporary" and f.used_ns > stale):
            continue
        with contextlib.suppress(FileNotFoundError):
            f.path.unlink()
            removed.append(f.path)
        total -= f.size
    return removed


def _owner(path: pathlib.Path) -> int | None:
    try:
        return path.lstat().st_uid
    except OSError:
        return None


@dataclasses.dataclass(frozen=True)
class CacheInfo:
    """What ``jaxgrasp cache info`` reports (:func:`cache_info`).

    Attributes:
      root: the cache root, None when the cache is off.
      folder: this version's folder (``root / version_key``), None when off.
      version_key: the name of this version's folder.
      exists: whether ``folder`` exists.
      problem: why the folder is not trusted, None when it is (or does not exist yet).
      programs: stored programs in ``folder``.
      jax_entries: JAX cache entries in ``folder``.
      bytes: the size of every cache file under ``root`` (all versions: what the cap covers).
      other_versions: versioned folders under ``root`` besides ``folder``.
      max_bytes: the cap (``$JAXGRASP_CACHE_MAX_BYTES``).
    """

    root: pathlib.Path | None
    folder: pathlib.Path | None
    version_key: str
    exists: bool
    problem: Untrusted | None
    programs: int
    jax_entries: int
    bytes: int
    other_versions: int
    max_bytes: int


def cache_info(path=None, environ=None) -> CacheInfo:
    """Return what the cache holds and whether it would be trusted, changing nothing.

    Args:
      path: the cache root (default :func:`cache_root`).
      environ: the environment to read (default ``os.environ``).

    Returns:
      A :class:`CacheInfo`.

    Raises:
      ValueError: ``$JAXGRASP_CACHE_MAX_BYTES`` is not a positive size.
    """
    limit = max_bytes(environ)
    key = version_key(*installed_versions())
    root = pathlib.Path(path).expanduser() if path is not None else cache_root(environ)
    if root is None:
        return CacheInfo(None, None, key, False, None, 0, 0, 0, 0, limit)
    folder = root / key
    problem = None
    try:
        problem = trust_problem(folder / _PROGRAMS, root)
    except FileNotFoundError:  # not created yet: check what exists
        with contextlib.suppress(FileNotFoundError):
            problem = trust_problem(folder if folder.exists() else root, root)
    files = cache_files(root)
    mine = [f for f in files if f.path.is_relative_to(folder)]
    versions = {f.path.relative_to(root).parts[0] for f in files} | (
        {p.name for p in root.iterdir() if _VERSION_DIR.match(p.name) and p.is_dir()}
        if root.is_dir() else set())
    return CacheInfo(
        root, folder, key, folder.is_dir(), problem,
        programs=sum(f.kind == "program" for f in mine),
        jax_entries=sum(f.kind == "jax" and f.path.name.endswith("-cache") for f in mine),
        bytes=sum(f.size for f in files), other_versions=len(versions - {key}),
        max_bytes=limit)


def describe_info(info: CacheInfo) -> str:
    """The lines ``jaxgrasp cache info`` prints."""
    if info.root is None:
        return f"compilation cache: off ({ENV_VAR} is off)\nversion key: {info.version_key}"
    if info.problem is not None:
        trust = (f"NOT TRUSTED: {info.problem.path}: {info.problem.reason}; nothing is read "
                 f"from it or written to it. Fix: {info.problem.fix}")
    else:
        trust = ("ok: every folder from the root down belongs to this user and only this "
                 "user can write it" + ("" if info.exists else " (the folder is created at "
                                        "the first use)"))
    others = (f", {info.other_versions} folder(s) of other versions included"
              if info.other_versions else "")
    return "\n".join([
        f"folder: {info.folder}",
        f"version key: {info.version_key}",
        f"trust check: {trust}",
        f"stored programs: {info.programs}",
        f"JAX cache entries: {info.jax_entries}",
        f"size: {info.bytes} bytes ({_human(info.bytes)}) of at most {info.max_bytes} bytes "
        f"({_human(info.max_bytes)}, {MAX_BYTES_VAR}){others}",
    ])


@dataclasses.dataclass(frozen=True)
class Cleared:
    """What :func:`clear_cache` removed.

    Attributes:
      root: the cache root, None when the cache is off (nothing removed).
      programs: stored programs removed.
      jax_files: JAX cache files removed.
      other_files: temporary and lock files removed.
      bytes: their size.
      folders: versioned folders removed.
    """

    root: pathlib.Path | None
    programs: int = 0
    jax_files: int = 0
    other_files: int = 0
    bytes: int = 0
    folders: int = 0


def clear_cache(path=None, environ=None) -> Cleared:
    """Remove every versioned folder of the cache root (all versions), with its files.

    Only :func:`version_key`'s folders are removed, so nothing else under the root is lost.
    Run it while no other jaxgrasp process uses the cache (one would compile again).

    Args:
      path: the cache root (default :func:`cache_root`).
      environ: the environment to read (default ``os.environ``).

    Returns:
      A :class:`Cleared` with the counts.
    """
    root = pathlib.Path(path).expanduser() if path is not None else cache_root(environ)
    if root is None:
        return Cleared(None)
    files = cache_files(root)
    count = collections.Counter(f.kind for f in files)
    folders = []
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        folders = [p for p in root.iterdir() if _VERSION_DIR.match(p.name)
                   and p.is_dir() and not p.is_symlink()]
    locks = sum((p / _PROGRAMS / _LOCK).exists() for p in folders)
    for folder in folders:
        shutil.rmtree(folder)
    return Cleared(root, programs=count["program"], jax_files=count["jax"],
                   other_files=count["temporary"] + locks, bytes=sum(f.size for f in files),
                   folders=len(folders))


def describe_cleared(cleared: Cleared) -> str:
    """The line ``jaxgrasp cache clear`` prints."""
    if cleared.root is None:
        return f"compilation cache: off ({ENV_VAR} is off); nothing removed"
    files = cleared.programs + cleared.jax_files + cleared.other_files
    return (f"removed {files} files ({cleared.programs} stored programs, {cleared.jax_files} "
            f"JAX cache files, {cleared.other_files} other), {cleared.bytes} bytes "
            f"({_human(cleared.bytes)}), in {cleared.folders} versioned folder(s) of "
            f"{cleared.root}")


def _human(n: int) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} bytes"


@dataclasses.dataclass
class Compilations:
    """What :func:`count_compilations` saw: XLA programs built in the block.

    Attributes:
      programs: programs JAX had to build (not in its in-memory cache).
      loaded: of those, read from the persistent cache instead of compiled.
      seconds: time spent building them (compiling or reading).
      names: the name of each program built, compiled or read from a cache (e.g.
        ``jit(pgr_enumerate)``).
    """

    programs: int = 0
    loaded: int = 0
    seconds: float = 0.0
    names: list = dataclasses.field(default_factory=list)

    @property
    def compiled(self) -> int:
        """Programs the XLA compiler compiled."""
        return self.programs - self.loaded


@contextlib.contextmanager
def count_compilations():
    """Yield a :class:`Compilations` that counts the programs built while the block runs
    (through ``jax.monitoring``; every thread of the process counts)."""
    import jax.monitoring as monitoring

    seen = Compilations()

    def on_duration(event, duration_secs, **kwargs):
        if event == _PROGRAM_EVENT:
            seen.programs += 1
            seen.seconds += duration_secs
            seen.names.append(str(kwargs.get("fun_name", "")))

    def on_event(event, **kwargs):
        if event == _HIT_EVENT:
            seen.loaded += 1
        elif event == _STORED_EVENT:
            seen.programs += 1
            seen.loaded += 1
            seen.names.append(str(kwargs.get("fun_name", "")))

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    try:
        yield seen
    finally:
        monitoring.unregister_event_duration_listener(on_duration)
        monitoring.unregister_event_listener(on_event)
