"""One forward benchmark row in a fresh process, printed as one JSON line (for ``ab.py``).

    python benchmarks/row.py --row paper --batch 4096 --steps 2000

``jit(shard_map(vmap(simulate)))`` over every host device on a CPU (one device elsewhere),
every scenario leaf batched, no trajectory; compile timed apart from the run, the run the best
of ``--reps`` calls after a warm-up call, blocked until ready. Uses only jaxvs's public API,
so that it runs against older checkouts too. Rows: ``paper`` (the Section 6 run),
``realistic`` (:func:`jaxvs.realistic_scenario`, noise keys per run) and ``three_link``
(:func:`jaxvs.three_link_scenario`).
"""

from __future__ import annotations

import argparse
import json
import os
import time

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--row", default="paper", choices=("paper", "realistic", "three_link"))
ap.add_argument("--batch", type=int, default=4096)
ap.add_argument("--steps", type=int, default=2000)
ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
ap.add_argument("--reps", type=int, default=2)
args = ap.parse_args()
cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_force_host_platform_device_count={cores}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, PartitionSpec as P  # noqa: E402

import jaxvs  # noqa: E402

if args.dtype == "float64":
    jax.config.update("jax_enable_x64", True)
preset = {"paper": jaxvs.paper_scenario, "realistic": jaxvs.realistic_scenario,
          "three_link": getattr(jaxvs, "three_link_scenario", None)}[args.row]
if preset is None:
    raise SystemExit(f"this jaxvs has no {args.row} scenario")
sc = preset(duration=round(args.steps * 1e-3, 9), dtype=args.dtype)
b = args.batch
batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a), (b,) + np.shape(a)),
                               sc)
keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(b))
noisy = float(np.asarray(sc.sensor.pixel_noise)) > 0


def run(s, k):
    r = jaxvs.simulate(s, save_every=0, key=k if noisy else None)
    return r.final.flat(), r.metrics.ise


devices = jax.devices() if jax.default_backend() == "cpu" else jax.devices()[:1]
f = jax.shard_map(jax.vmap(run), mesh=Mesh(np.array(devices), ("batch",)),
                  in_specs=(P("batch"), P("batch")), out_specs=P("batch"), check_vma=False)
t0 = time.perf_counter()
c = jax.jit(f).lower(batch, keys).compile(compiler_options=jaxvs.compiler_options())
t_compile = time.perf_counter() - t0
jax.block_until_ready(c(batch, keys))
best = float("inf")
for _ in range(args.reps):
    t0 = time.perf_counter()
    out = jax.block_until_ready(c(batch, keys))
    best = min(best, time.perf_counter() - t0)
steps = args.steps  # plant steps (run-steps) per run
print(json.dumps({"row": args.row, "device": devices[0].device_kind,
                  "devices": len(devices), "batch": b, "dtype": args.dtype, "steps": steps,
                  "compile_s": t_compile, "run_s": best, "run_steps_per_s": b * steps / best,
                  "finite": bool(np.all(np.isfinite(np.asarray(out[0]))))}))
