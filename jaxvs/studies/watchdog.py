"""A lost process of a multi-process study (``jax.distributed``): the survivors stop within
seconds with one message, instead of a Gloo traceback and, when jax's shutdown barrier gives
up (``heartbeat_timeout_seconds``, 100 s), a C++ fatal error (exit 134).

Every process writes a heartbeat (a counter) into the key-value store of jax's coordination
service (``jax._src.distributed.global_state.client``) every :data:`PERIOD_S` seconds, from
a daemon thread, and reads the other processes' heartbeats. A process whose heartbeat has
not changed for :data:`TIMEOUT_S` seconds is lost (it crashed, was killed, or its host or
network failed); one whose main thread ended with an uncaught exception says so at once.
Every survivor then prints one line to stderr::

    error: process 1 of 2 is lost (no heartbeat for 10 s: it crashed, was killed, or its
    host or network failed); process 0 stops too. The finished chunks are kept in OUT:
    start every process again with --resume to continue

releases its output-folder locks and ends at once (``os._exit(EXIT_LOST)``): a collective
that waits for a lost process cannot be cancelled, and the normal exit would wait at jax's
shutdown barrier. A collective that fails in the main thread first (a Gloo error: the lost
peer's connection was reset) waits for the watchdog's verdict (:func:`collective`). A
process that ends normally marks its heartbeat ``done`` at exit and is not watched any
more.

Limit (measured with jax/jaxlib 0.10.2): process 0 runs the coordination service. When it
is lost, jaxlib ends every other process at once with its own fatal error ("Terminating
process because the JAX distributed service detected fatal errors", exit 134), before any
Python code can run: the client's ``missed_heartbeat_callback`` would have to be set, and
a Python callback given to it aborts (``std::bad_cast`` on its ``absl::Status`` argument).
What process 0 finished is kept all the same, and ``--resume`` continues (reporting and
taking over the lock it left, docs/bad_inputs.md).

The start (:func:`start_deadline`, used by :func:`jaxvs.studies.init_distributed`): every
process says on stderr what it waits for (the coordinator's address, its process id, the
number of processes) and gives up after a timeout (:data:`START_TIMEOUT_S`, 300 s; set by
the ``timeout`` argument, the scripts' ``--distributed-timeout`` or the environment variable
:data:`START_TIMEOUT_ENV`) with one message naming them (exit :data:`EXIT_LOST`), before
jaxlib's own ``initialization_timeout`` (set 60 s later) would end it with a fatal error
(exit 134) while a peer never comes.
"""

from __future__ import annotations

import atexit
import contextlib
import math
import os
import sys
import threading
import time

PERIOD_S = 1.0    # s between heartbeats
TIMEOUT_S = 10.0  # s without a new heartbeat after which a process is lost
START_GRACE = 6   # a process never heard from is lost after START_GRACE * TIMEOUT_S
EXIT_LOST = 1     # exit code of the survivors (as a file error: the chunks are kept)
_KEY = "jaxvs/heartbeat/{}"
START_TIMEOUT_S = 300.0  # s a process waits at the start for every process to connect
START_TIMEOUT_ENV = "JAXVS_DISTRIBUTED_TIMEOUT"
JAX_TIMEOUT_MARGIN_S = 60  # jaxlib's initialization_timeout: this much after ours

_WATCHDOG = None
_OUT = [None]  # the folder whose finished chunks the message names


def set_out(folder):
    """Name ``folder`` as the one whose finished chunks are kept (in the message)."""
    _OUT[0] = None if folder is None else str(folder)


class Watchdog:
    """The heartbeat thread of this process (module docstring)."""

    def __init__(self, client, me, n, timeout=TIMEOUT_S, period=PERIOD_S):
        self.client, self.me, self.n = client, me, n
        self.timeout, self.period = float(timeout), float(period)
        self.stopped = threading.Event()
        self.verdict = threading.Event()
        self._lock = threading.Lock()
        self._reported = False
        self.thread = threading.Thread(target=self._run, name="jaxvs-watchdog", daemon=True)

    def start(self):
        self._set(0)
        self.thread.start()
        atexit.register(self.stop)
        prev = sys.excepthook

        def hook(kind, value, tb):  # the main thread ends with an error: say so at once
            self._set("failed")
            prev(kind, value, tb)

        sys.excepthook = hook
        return self

    def stop(self):
        """This process ends normally: stop watching and tell the others."""
        if not self.stopped.is_set():
            self.stopped.set()
            self._set("done")

    def _set(self, value):
        try:
            self.client.key_value_set(_KEY.format(self.me), str(value), allow_overwrite=True)
            return True
        except Exception:  # noqa: BLE001 (the service is unreachable)
            return False

    def _get(self, p):
        try:
            return self.client.key_value_try_get(_KEY.format(p))
        except Exception:  # noqa: BLE001 (not written yet, or the service is unreachable)
            return None

    def _run(self):
        t0 = time.monotonic()
        last = {p: (None, t0) for p in range(self.n) if p != self.me}
        ok_since = t0  # the last time the coordination service answered
        beat = 0
        while not self.stopped.wait(self.period):
            if not _client_is(self.client):  # jax.distributed.shutdown() was called
                self.stopped.set()
                return
            beat += 1
            now = time.monotonic()
            if self._set(beat):
                ok_since = now
            elif self.stopped.is_set():
                return
            elif now - ok_since > self.timeout:
                self._report(0, f"its coordination service has not answered for "
                                f"{self.timeout:g} s: it crashed, was killed, or its host "
                                f"or network failed")
            for p in list(last):
                v = self._get(p)
                if v == "done":
                    del last[p]
                elif v == "failed":
                    self._report(p, "it ended with an error: see its output")
                elif v is not None and v != last[p][0]:
                    last[p] = (v, now)
                elif now - last[p][1] > self.timeout * (START_GRACE if last[p][0] is None
                                                        else 1):
                    self._report(p, f"no heartbeat for {self.timeout:g} s: it crashed, was "
                                    f"killed, or its host or network failed")
            if self.stopped.is_set():
                return

    def _report(self, p, why):
        """Print the one message, release the folder locks and end this process."""
        with self._lock:
            if self._reported or self.stopped.is_set():
                return
            self._reported = True
        from .._io import release_all_locks

        out = _OUT[0]
        kept = (f"The finished chunks are kept in {out}" if out else
                "The finished chunks of a study are kept in its output folder")
        msg = (f"error: process {p} of {self.n} is lost ({why}); process {self.me} stops "
               f"too. {kept}: start every process again with --resume to continue")
        try:
            sys.stdout.flush()
        except Exception:  # noqa: BLE001
            pass
        os.write(2, (msg + "\n").encode())
        release_all_locks()
        self.verdict.set()
        if self.me == 0 and self.n > 2:
            time.sleep(2 * self.period)  # the coordinator goes last: the others report first
        os._exit(EXIT_LOST)

    def wait_verdict(self):
        """Called after a collective failed: wait for the heartbeats to tell whether a process
        is lost (then this process ends in :meth:`_report`); returns if none is."""
        self.verdict.wait(self.timeout + 3 * self.period)


def _client_is(client):
    """Whether ``client`` is still jax's coordination client (not shut down or replaced)."""
    try:
        from jax._src.distributed import global_state
    except ImportError:
        return False
    return global_state.client is client


def ensure_started(timeout=TIMEOUT_S):
    """Start this process's watchdog once ``jax.distributed`` runs with several processes
    (a no-op otherwise, or when the coordination client offers no key-value store)."""
    global _WATCHDOG
    if _WATCHDOG is not None:
        return _WATCHDOG
    import jax

    if jax.process_count() == 1:
        return None
    try:
        from jax._src.distributed import global_state
        client = global_state.client
    except ImportError:
        return None
    if client is None or not all(hasattr(client, m) for m in ("key_value_set",
                                                              "key_value_try_get")):
        return None
    _WATCHDOG = Watchdog(client, jax.process_index(), jax.process_count(), timeout).start()
    return _WATCHDOG


def collective(fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, a collective of every process. If it raises while the
    watchdog runs, wait for its verdict first: a lost process ends this one with the
    message (module docstring); otherwise the error is raised as it is."""
    try:
        return fn(*args, **kwargs)
    except Exception:
        if _WATCHDOG is not None:
            _WATCHDOG.wait_verdict()
        raise


# --- the start --------------------------------------------------------------------------------

def start_timeout(timeout=None) -> float:
    """The start's timeout in seconds: ``timeout`` if given, else the environment variable
    :data:`START_TIMEOUT_ENV`, else :data:`START_TIMEOUT_S`; a number > 0 (a bad one raises
    :class:`~jaxvs.errors.StudyError` naming where it came from)."""
    from .._checks import is_integer
    from ..errors import StudyError

    where = "timeout"
    if timeout is None:
        text = os.environ.get(START_TIMEOUT_ENV, "").strip()
        if not text:
            return START_TIMEOUT_S
        where = f"the environment variable {START_TIMEOUT_ENV}"
        try:
            timeout = float(text)
        except ValueError:
            timeout = text
    ok = (not isinstance(timeout, bool) and (is_integer(timeout) or isinstance(
        timeout, float)) and math.isfinite(timeout) and timeout > 0)
    if not ok:
        raise StudyError(f"{where} (of the jax.distributed start) must be a number of "
                         f"seconds > 0, got {timeout!r}")
    return float(timeout)


def _who(process_id, num_processes):
    if process_id is None or num_processes is None:
        return "this process"
    return f"process {process_id} of {num_processes}"


@contextlib.contextmanager
def start_deadline(coordinator, process_id, num_processes, timeout):
    """For the block (``jax.distributed.initialize``): say on stderr what this process waits
    for, and if the block has not ended after ``timeout`` seconds print one message naming
    the coordinator and the processes, release the folder locks and end the process
    (``os._exit(EXIT_LOST)``: the wait inside jaxlib cannot be cancelled)."""
    who = _who(process_id, num_processes)
    coordinator = coordinator or "(detected from the cluster's environment)"
    n = "every process" if num_processes is None else f"all {num_processes} processes"
    os.write(2, (f"jaxvs: {who}: waiting for {n} to connect to the coordinator "
                 f"{coordinator} (process 0 runs it); giving up after {timeout:g} s "
                 f"(--distributed-timeout, {START_TIMEOUT_ENV})\n").encode())
    done = threading.Event()

    def give_up():
        if done.wait(timeout):
            return
        ids = ("every process" if num_processes is None else
               f"every process, --process-id 0 to {num_processes - 1},")
        msg = (f"error: {who}: not every process connected to the coordinator {coordinator} "
               f"within {timeout:g} s (--distributed-timeout, {START_TIMEOUT_ENV}); start "
               f"{ids} with the same --coordinator and --num-processes, or give a longer "
               f"timeout")
        try:
            sys.stdout.flush()
        except Exception:  # noqa: BLE001
            pass
        os.write(2, (msg + "\n").encode())
        from .._io import release_all_locks

        release_all_locks()
        os._exit(EXIT_LOST)

    thread = threading.Thread(target=give_up, name="jaxvs-start-deadline", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
