"""Several processes of one study (``jax.distributed``): the start
(:func:`init_distributed`), what process 0 alone does and tells the others (:func:`on_main`)
and the global order of the devices (:func:`slots`).

Call :func:`init_distributed` first in every process and make the same calls in every process.
``jax.devices()`` is then the global device list; each process builds the whole chunk (cheap
and deterministic), runs the slices of its own devices, and the slices are gathered on every
process (``multihost_utils.process_allgather``). Process 0 alone reads and writes files and
shows progress; what it finds (resume state, a file error) is broadcast (:func:`on_main`), so
an error stops every process with the same message. A lost process stops the others within
seconds with one message (:mod:`jaxvs.studies.watchdog`).

This is the path for multi-device SPMD (a GPU pod, hosts started together). Independent
workers that come and go (a Dask cluster, SLURM) are :mod:`jaxvs.studies.executor`'s.
"""

from __future__ import annotations

import io
import json
import math
import os

import jax
import numpy as np
from jax.experimental import multihost_utils

from .._checks import is_integer
from ..errors import StudyError
from . import watchdog
from .watchdog import collective


def init_distributed(timeout=None, **kwargs):
    """``jax.distributed.initialize(**kwargs)`` (coordinator address, process count and id;
    on SLURM / cloud TPU they are detected) before any JAX work, and this process's watchdog
    of lost processes (:mod:`jaxvs.studies.watchdog`); returns ``(process index, process
    count)``. Once started, a second call only checks ``num_processes`` and ``process_id``
    against the running setup (so that several studies can run in one process).

    While it waits for every process to connect, each process says on stderr what it waits
    for (coordinator address, process id, number of processes); after ``timeout`` seconds
    (default: the environment variable ``JAXVS_DISTRIBUTED_TIMEOUT``, else 300 s; the
    scripts' ``--distributed-timeout``) it gives up with one message and ends (exit 1)
    (:func:`jaxvs.studies.watchdog.start_deadline`)."""
    kwargs = {k: int(v) if is_integer(v) else v for k, v in kwargs.items()}  # np.int64 too
    if jax.distributed.is_initialized():
        now = {"num_processes": jax.process_count(), "process_id": jax.process_index()}
        bad = {k: v for k, v in kwargs.items() if k in now and v is not None and v != now[k]}
        if bad:
            raise StudyError(f"jax.distributed already runs with {now}, not {bad}")
    else:
        timeout = watchdog.start_timeout(timeout)
        # jaxlib's own limit ends the process with a fatal error: ours speaks first
        kwargs.setdefault("initialization_timeout",
                          int(math.ceil(timeout)) + watchdog.JAX_TIMEOUT_MARGIN_S)
        coordinator = (kwargs.get("coordinator_address")
                       or os.environ.get("JAX_COORDINATOR_ADDRESS"))
        with watchdog.start_deadline(coordinator, kwargs.get("process_id"),
                                     kwargs.get("num_processes"), timeout):
            jax.distributed.initialize(**kwargs)
    watchdog.ensure_started()
    return jax.process_index(), jax.process_count()



def on_main(fn):
    """Run ``fn()`` on process 0 only and give its result to every process.

    ``fn`` returns ``(info, arrays)``: a JSON-able ``info`` and a dict of NumPy arrays (sent
    bit for bit, any dtype). With one process this is just ``fn()``. With several, an
    exception in ``fn`` is re-raised on process 0 and raised on every other process as a
    :class:`~jaxvs.StudyError` with the same message, so no process waits for one that stopped.
    """
    if jax.process_count() == 1:
        return fn()
    watchdog.ensure_started()
    main = jax.process_index() == 0
    data = b""
    error = None
    if main:
        try:
            info, arrays = fn()
            meta = json.dumps({"info": info}).encode()
        except Exception as exc:  # noqa: BLE001 (every process must hear of it)
            error = exc
            info, arrays = None, {}
            meta = json.dumps({"error": str(exc) or type(exc).__name__}).encode()
        buf = io.BytesIO()
        np.savez(buf, __meta__=np.frombuffer(meta, np.uint8), **arrays)
        data = buf.getvalue()
    n = int(collective(multihost_utils.broadcast_one_to_all,
                       np.array([len(data)], np.int32))[0])
    size = 1 << max(10, (n - 1).bit_length())  # few distinct shapes: few compiled broadcasts
    raw = np.zeros(size, np.uint8)
    if main:
        raw[:n] = np.frombuffer(data, np.uint8)
    raw = np.asarray(collective(multihost_utils.broadcast_one_to_all, raw), np.uint8)
    if main:
        if error is not None:
            raise error
        return info, arrays
    with np.load(io.BytesIO(raw[:n].tobytes())) as z:
        meta = json.loads(z["__meta__"].tobytes())
        arrays = {k: z[k] for k in z.files if k != "__meta__"}
    if "error" in meta:
        raise StudyError(meta["error"])
    return meta["info"], arrays


def slots():
    """The global device order (by process, then id) and this process's slot numbers."""
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    counts = {}
    for d in devices:
        counts[d.process_index] = counts.get(d.process_index, 0) + 1
    if len(set(counts.values())) > 1:
        raise StudyError(f"every process needs the same number of devices, got {counts} "
                         f"(process: devices)")
    me = jax.process_index()
    local = [(g, d) for g, d in enumerate(devices) if d.process_index == me]
    return devices, local
