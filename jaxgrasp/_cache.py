"""JAX's persistent compilation cache, pointed at a versioned folder of the user's cache.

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
``programs`` of the same folder (:func:`stored_program`). Their key covers what the
executable depends on: the function, its static arguments, the shapes, dtypes and pytree
structure of its inputs, the jaxgrasp source files themselves (a changed file never reuses
an old program), the jax configuration that changes programs, ``XLA_FLAGS``, the devices
(their kind and count) and the host's CPU.

The cache is trusted code: whoever can write to the folder can make this process run
anything. The folders are created private to the user (mode 0700).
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
import warnings

import numpy as np

from jaxgrasp._io import atomic_path

ENV_VAR = "JAXGRASP_CACHE_DIR"
_OFF = ("", "0", "off", "false", "no", "none")
# JAX's monitoring events: one per program it needs (compiled or read from the persistent
# cache), and one per program read from the persistent cache
_PROGRAM_EVENT = "/jax/core/compile/backend_compile_duration"
_HIT_EVENT = "/jax/compilation_cache/cache_hits"
# ours: a program read whole from the stored programs (nothing traced, lowered or compiled)
_STORED_EVENT = "/jaxgrasp/stored_program_loaded"
# the stored programs' folder (None: not enabled) and those already loaded in this process
_program_dir: pathlib.Path | None = None
_loaded: collections.OrderedDict = collections.OrderedDict()
#: stored programs kept loaded in a process, the least recently used dropped first (each
#: holds its compiled code: a long process that meets many shapes stays bounded)
MAX_LOADED = 64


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


def enable_compilation_cache(path=None) -> pathlib.Path | None:
    """Keep jaxgrasp's compiled programs on disk, so that a later process skips compiling them.

    Points JAX's persistent compilation cache (``jax_compilation_cache_dir``) at a folder
    keyed by the jaxgrasp, jax and jaxlib versions (see :func:`cache_directory`) and caches
    every program whatever its compile time and size. The measures' programs (on one device
    or several) are also stored whole in its subfolder ``programs`` (:func:`stored_program`),
    so that a later process does not even trace them. Call it once, early, before the first
    computation; a later call with another folder moves the cache there. Process-wide: it
    changes ``jax.config`` for every JAX program of this process.

    Args:
      path: root folder of the cache (default ``$JAXGRASP_CACHE_DIR``, else
        ``$XDG_CACHE_HOME/jaxgrasp``, else ``~/.cache/jaxgrasp``).

    Returns:
      The folder in use, or None when ``JAXGRASP_CACHE_DIR`` is ``off`` / ``0`` / empty (then
      nothing is changed) or the folder cannot be created (a warning says why).

    Example:
      >>> import jaxgrasp
      >>> jaxgrasp.enable_compilation_cache()                 # doctest: +SKIP
      PosixPath('/home/me/.cache/jaxgrasp/jaxgrasp-0.1.0_jax-0.10.2_jaxlib-0.10.2')
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    folder = cache_directory(path)
    if folder is None:
        return None
    try:
        folder.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        folder.mkdir(mode=0o700, exist_ok=True)
    except OSError as err:
        warnings.warn(f"compilation cache: cannot create {folder} ({err}); compiling "
                      f"without a cache (set {ENV_VAR} to another folder, or to 'off')",
                      RuntimeWarning, stacklevel=2)
        return None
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
    global _program_dir
    programs = folder / "programs"
    try:
        programs.mkdir(mode=0o700, exist_ok=True)
        _program_dir = programs
    except OSError:
        _program_dir = None  # JAX's cache alone
    return folder


def release_stored_programs() -> None:
    """Forget the stored programs loaded by this process (the files stay)."""
    _loaded.clear()


@functools.lru_cache(maxsize=1)
def _environment_key() -> str:
    """What a compiled program depends on besides its function and inputs."""
    import jax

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
    dev = jax.local_devices()[0]
    # every setting but the caches' and the logs' (an irrelevant one costs a compilation at
    # worst, a missing relevant one would reuse a wrong program)
    flags = {k: repr(v) for k, v in sorted(jax.config.values.items())
             if not k.startswith(("jax_compilation_cache", "jax_persistent_cache", "jax_log",
                                  "jax_explain", "jax_enable_compilation_cache"))}
    return repr((installed_versions(), h.hexdigest(), flags, os.environ.get("XLA_FLAGS", ""),
                 dev.platform, dev.device_kind, len(jax.local_devices()), platform.machine(),
                 hashlib.sha256(cpu.encode()).hexdigest()))


def _program_key(fn, args, static) -> str | None:
    """The stored program's file name, None when ``args`` cannot use a stored program
    (traced, or placed anywhere but on the first local device)."""
    import jax

    leaves, tree = jax.tree_util.tree_flatten(args)
    first = jax.local_devices()[0]
    sig = []
    for x in leaves:
        if isinstance(x, jax.core.Tracer):
            return None
        if isinstance(x, jax.Array):
            if x.sharding.device_set != {first}:
                return None
            sig.append((x.shape, str(x.dtype), bool(x.weak_type)))
        else:
            a = np.asarray(x)
            sig.append((a.shape, str(a.dtype), not isinstance(x, (np.ndarray, np.generic))))
    key = repr((fn.__module__, fn.__qualname__, sorted(static.items()), str(tree), sig,
                _environment_key()))
    stem = re.sub(r"[^A-Za-z0-9]+", "_", fn.__qualname__).strip("_") or "program"
    return f"{stem}-{hashlib.sha256(key.encode()).hexdigest()[:32]}.pkl"


def stored_program(fn, args: tuple, **static):
    """``fn(*args, **static)`` for a jitted ``fn`` whose static arguments are ``static``,
    through a stored program when :func:`enable_compilation_cache` is on.

    A program is stored the first time it is compiled (then JAX's cache has it too) and
    read back by later processes without tracing, lowering or compiling. A program that
    runs on ``n_dev`` devices (its static argument, default 1) is loaded onto the first
    ``n_dev`` local devices; the key covers the process's device count. Calls under a JAX
    transformation (traced arguments), with inputs placed on another device than the
    first, or with the cache off go through ``fn`` as usual; so does any program that
    cannot be serialized.
    """
    folder = _program_dir
    if folder is None:
        return fn(*args, **static)
    n_dev = int(static.get("n_dev", 1))
    name = _program_key(fn, args, static)
    if name is None:
        return fn(*args, **static)
    compiled = _loaded.get(name)
    if compiled is not None:
        _loaded.move_to_end(name)
    else:
        compiled = _read_program(folder / name, f"jit({fn.__name__})", n_dev)
        if compiled is None:
            with count_compilations() as seen:
                compiled = fn.trace(*args, **static).lower().compile()
            # only a program compiled here is stored: one read from JAX's cache serializes
            # without some of its functions (jaxlib 0.10.2: "Function ... not found" when the
            # stored copy runs). Any cache hit meanwhile, of any thread, counts.
            if not seen.loaded:
                _write_program(folder / name, compiled)
        _loaded[name] = compiled
        while len(_loaded) > MAX_LOADED:
            _loaded.popitem(last=False)
    if n_dev != 1:
        import jax

        # a program on several devices takes its inputs replicated over them (a direct call
        # of ``fn`` copies them there itself; a compiled one only checks)
        args = jax.device_put(args, compiled.input_shardings[0])
    return compiled(*args)


def _read_program(path: pathlib.Path, fun_name: str = "", n_dev: int = 1):
    import jax
    import jax.monitoring as monitoring
    from jax.experimental import serialize_executable

    try:
        with open(path, "rb") as f:
            payload, in_tree, out_tree = pickle.load(f)
        compiled = serialize_executable.deserialize_and_load(
            payload, in_tree, out_tree, execution_devices=jax.local_devices()[:n_dev])
    except FileNotFoundError:
        return None
    except Exception:  # noqa: BLE001 - a damaged or foreign file: dropped, compiled anew
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    monitoring.record_event(_STORED_EVENT, fun_name=fun_name)
    return compiled


def _write_program(path: pathlib.Path, compiled) -> None:
    from jax.experimental import serialize_executable

    try:
        blob = pickle.dumps(serialize_executable.serialize(compiled))
    except Exception:  # noqa: BLE001 - not serializable (e.g. constants): JAX's cache only
        return
    # whole or not at all: another process may read the folder meanwhile; a program that
    # cannot be written is compiled again by the next process
    with contextlib.suppress(OSError), atomic_path(path) as tmp:
        tmp.write_bytes(blob)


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
