"""Ctrl-C during a run: answered at once, a second one stops at once; work in background."""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import signal
import sys
import threading

#: what the first Ctrl-C of a run prints (on stderr, at once)
FIRST_CTRL_C = ("\njaxgrasp: Ctrl-C: stopping once the chunk being scored is committed "
                "(Ctrl-C again to stop now; that chunk is then dropped)")


class StopNow(KeyboardInterrupt):
    """The second Ctrl-C of a run: the block of :func:`ctrl_c` ends at once."""


@dataclasses.dataclass
class Stop:
    """What Ctrl-C asked of the block of :func:`ctrl_c`: ``requested`` after the first
    (stop at the next chunk boundary), ``now`` after the second (the block has ended)."""

    requested: bool = False
    now: bool = False


@contextlib.contextmanager
def ctrl_c():
    """Yield a :class:`Stop` that SIGINT sets while the block runs.

    The first SIGINT sets ``requested`` and says so on stderr at once (the block's waits are
    interruptible, :func:`in_background`); the second sets ``now`` and raises
    :class:`StopNow` where the block is, which this context swallows: the block ends, and the
    caller reads what it had finished. Later ones are ignored until the block has ended;
    then the previous handler is back. Outside the main thread (signal handlers run only
    there) Ctrl-C behaves as usual.
    """
    stop = Stop()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def on_sigint(signum, frame):
        if stop.now:
            return
        if stop.requested:
            stop.now = True
            raise StopNow
        stop.requested = True
        print(FIRST_CTRL_C, file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield stop
    except StopNow:
        pass
    finally:
        signal.signal(signal.SIGINT, previous)


def in_background(items):
    """Yield the items of the iterable ``items``, produced on a daemon thread.

    The caller's waits for the next item are ones a signal interrupts at once (its handler
    runs in the waiting main thread), and an iteration abandoned after a second Ctrl-C does
    not keep the process alive. An exception of ``items`` is raised again in the caller.
    """
    out = queue.Queue()

    def produce():
        try:
            for x in items:
                out.put((True, x))
        except BaseException as err:  # noqa: BLE001 - raised again by the caller
            out.put((False, err))
        finally:
            out.put((None, None))

    threading.Thread(target=produce, daemon=True).start()
    while True:
        ok, x = out.get()
        if ok is None:
            return
        if not ok:
            raise x
        yield x
