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

The cache is trusted code: whoever can write to the folder can make this process run
anything. The folders are created private to the user (mode 0700).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
import warnings

ENV_VAR = "JAXGRASP_CACHE_DIR"
_OFF = ("", "0", "off", "false", "no", "none")
# JAX's monitoring events: one per program it needs (compiled or read from the persistent
# cache), and one per program read from the persistent cache
_PROGRAM_EVENT = "/jax/core/compile/backend_compile_duration"
_HIT_EVENT = "/jax/compilation_cache/cache_hits"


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
    every program whatever its compile time and size. Call it once, early, before the first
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
    return folder


@dataclasses.dataclass
class Compilations:
    """What :func:`count_compilations` saw: XLA programs built in the block.

    Attributes:
      programs: programs JAX had to build (not in its in-memory cache).
      loaded: of those, read from the persistent cache instead of compiled.
      seconds: time spent building them (compiling or reading).
    """

    programs: int = 0
    loaded: int = 0
    seconds: float = 0.0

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

    def on_event(event, **kwargs):
        if event == _HIT_EVENT:
            seen.loaded += 1

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    try:
        yield seen
    finally:
        monitoring.unregister_event_duration_listener(on_duration)
        monitoring.unregister_event_listener(on_event)
