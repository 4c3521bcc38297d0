"""Child processes that end with the process that started them, whatever ended it.

``teleop-demo`` starts the relay and the two stations, ``teleop-sweep`` its Dask workers. A
supervisor that is stopped with SIGINT or SIGTERM stops its children itself, in order; one
that is SIGKILLed cannot, so each child watches it:

* the supervisor starts its children with :func:`child_env` (its pid in
  ``TELEOP_PARENT_PID``);
* each child calls :func:`end_with_parent` first thing (the stations and the relay in
  ``main()``, a sweep worker in each case). On Linux the kernel then notifies the child
  the moment its parent dies (``prctl(PR_SET_PDEATHSIG)``, set on the calling thread,
  which must live as long as the process: the main thread), and the child sends itself
  SIGTERM, once; elsewhere a daemon thread polls the parent pid.

The stations and the relay take SIGTERM along their normal shutdown path
(:func:`plumbing.realtime.install_shutdown_signals`): the loop ends, a station applies zero
torque to its device, and the MCAP log is finalized. Stop times:
``benchmarks/bench_supervisor.py``.

Standard library only.
"""

from __future__ import annotations

import ctypes
import os
import signal
import threading
import time
from collections.abc import Callable

#: The supervisor's pid, in the environment of its children.
PARENT_PID_ENV = "TELEOP_PARENT_PID"
#: What the kernel sends a child whose supervisor died (see :func:`end_with_parent`).
NOTICE_SIGNAL = signal.SIGUSR1
_PR_SET_PDEATHSIG = 1
# How often the fallback thread (no prctl) checks the parent. [s]
POLL_S = 0.2


def child_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a child that must end with this process.

    Args:
        base: Environment to extend (default ``os.environ``).

    Returns:
        A copy of ``base`` with ``TELEOP_PARENT_PID`` set to this process's pid.
    """
    env = dict(os.environ if base is None else base)
    env[PARENT_PID_ENV] = str(os.getpid())
    return env


def _set_pdeathsig(sig: int) -> bool:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, ctypes.c_ulong(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _watch(parent: int, fire: Callable[[], None]) -> None:
    while os.getppid() == parent:
        time.sleep(POLL_S)
    fire()


def end_with_parent(sig: int = signal.SIGTERM) -> bool:
    """Receive ``sig`` once when the supervisor named in ``TELEOP_PARENT_PID`` dies.

    A no-op without the variable, and in a grandchild that inherited it (its parent is not
    the supervisor, which still runs). If the supervisor is already gone, ``sig`` is sent
    at once. Call it from the main thread (the kernel ties the setting to the calling
    thread, and the notice's handler is a Python signal handler).

    The kernel sends the parent-death signal again each time the orphan passes to another
    thread of the dying parent (a Python parent has several, numpy's among them): a child
    got SIGTERM twice in 2 of 5 tries, and a second SIGTERM means "stop now, never mind
    the log" to the stations. So the kernel's notice is :data:`NOTICE_SIGNAL`, and only its
    first delivery becomes ``sig``. SIGKILL, which nothing handles, is sent directly.

    Args:
        sig: Signal to receive: SIGTERM for a process that shuts down cleanly on it,
            SIGKILL for one that has nothing to save (then any thread may call this).

    Returns:
        Whether the process now ends with its supervisor.
    """
    try:
        parent = int(os.environ.get(PARENT_PID_ENV, ""))
    except ValueError:
        return False
    if os.getppid() != parent and _alive(parent):
        return False  # inherited from a grandparent: not ours to watch
    fired: list[bool] = []

    def fire() -> None:
        if not fired:
            fired.append(True)
            os.kill(os.getpid(), sig)

    notice = sig
    if sig != signal.SIGKILL:
        notice = NOTICE_SIGNAL
        signal.signal(notice, lambda signum, frame: fire())
    if not _set_pdeathsig(notice):
        watch = threading.Thread(target=_watch, args=(parent, fire), name="parent-watch")
        watch.daemon = True
        watch.start()
    if os.getppid() != parent:  # gone before the prctl: nobody will send the notice
        fire()
    return True
