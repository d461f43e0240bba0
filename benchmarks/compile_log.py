"""Where the test suite's compile time goes: every XLA compilation of a pytest run, logged.

As a pytest plugin it records, for each program a test process compiles, its JAX cache key
(the hash of the program, its devices and options: two compilations with one key compiled
the same program), its name, its XLA compile time and the test that compiled it, one JSON
line per compilation in ``$JAXVS_COMPILE_LOG/<pid>.jsonl``; as a script it summarises a
folder of such logs: the total, how much of it compiled a program again (anywhere, or in the
worker that had compiled it before) and the tests and modules that compiled the most::

    JAXVS_COMPILE_LOG=/tmp/compiles PYTHONPATH=benchmarks python -m pytest -p compile_log
    python benchmarks/compile_log.py /tmp/compiles

The compile time is measured around ``jax._src.compiler.compile_or_get_cached`` (JAX's
private function that every jit's compilation goes through in jax 0.10): XLA's passes and
LLVM, not tracing or lowering. The key is computed a second time for the log, as JAX
computes it for its persistent cache; nothing else changes. Programs compiled in the
subprocesses that tests start (scripts, commands) are not seen.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time
from pathlib import Path

ENV = "JAXVS_COMPILE_LOG"
_test = [None]  # node id of the test running now in this process


def _install(folder: Path) -> None:
    from jax._src import cache_key, compiler

    folder.mkdir(parents=True, exist_ok=True)
    out = open(folder / f"{os.getpid()}.jsonl", "a", buffering=1)  # closed at exit
    compile_ = compiler.compile_or_get_cached

    def logged(backend, computation, devices, compile_options, *args, **kwargs):
        key = cache_key.get(computation, devices, compile_options, backend)
        start = time.perf_counter()
        executable = compile_(backend, computation, devices, compile_options, *args, **kwargs)
        seconds = time.perf_counter() - start
        name = str(computation.operation.attributes["sym_name"]).strip('"')
        out.write(json.dumps({"key": key, "name": name, "s": seconds, "test": _test[0],
                              "at": time.time()}) + "\n")
        return executable

    compiler.compile_or_get_cached = logged


def pytest_configure(config):
    folder = os.environ.get(ENV)
    if not folder:
        raise RuntimeError(f"compile_log: set {ENV} to the folder for the logs")
    _install(Path(folder))


def pytest_runtest_protocol(item, nextitem):
    _test[0] = item.nodeid  # returns None: pytest runs the test as usual


def read(folder) -> list[dict]:
    """Every logged compilation in ``folder``, in time order, each with its ``worker`` (pid)."""
    rows = []
    for path in sorted(Path(folder).glob("*.jsonl")):
        for line in path.read_text().splitlines():
            rows.append({**json.loads(line), "worker": path.stem})
    return sorted(rows, key=lambda r: r["at"])


def summary(rows: list[dict]) -> dict:
    """Totals of ``rows`` (:func:`read`): compilations, XLA seconds, the seconds spent
    compiling a key compiled before (anywhere, and in the same worker), by test and module."""
    seen, seen_here = set(), set()
    again = again_here = 0.0
    by_test = collections.Counter()
    for r in rows:
        if r["key"] in seen:
            again += r["s"]
        if (r["worker"], r["key"]) in seen_here:
            again_here += r["s"]
        seen.add(r["key"])
        seen_here.add((r["worker"], r["key"]))
        by_test[r["test"] or "(outside a test)"] += r["s"]
    by_module = collections.Counter()
    for test, s in by_test.items():
        by_module[test.split("::")[0]] += s
    return {"compiles": len(rows), "programs": len(seen),
            "workers": len({r["worker"] for r in rows}), "seconds": sum(r["s"] for r in rows),
            "again_s": again, "again_same_worker_s": again_here,
            "by_test": by_test.most_common(), "by_module": by_module.most_common()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help=f"the folder of the logs (the run's {ENV})")
    ap.add_argument("--top", type=int, default=15, help="tests and modules to list (15)")
    args = ap.parse_args(argv)
    rows = read(args.folder)
    if not rows:
        print(f"compile_log: no compilations logged in {args.folder}", file=sys.stderr)
        return 1
    s = summary(rows)
    print(f"{s['compiles']} compilations of {s['programs']} programs in {s['workers']} "
          f"process(es): {s['seconds']:.0f} s of XLA compiling")
    print(f"compiling a program again: {s['again_s']:.0f} s "
          f"({s['again_same_worker_s']:.0f} s in the process that had compiled it before)")
    print(f"the programs once each: {s['seconds'] - s['again_s']:.0f} s")
    for title, items in (("tests", s["by_test"]), ("modules", s["by_module"])):
        print(f"\nXLA seconds by {title}:")
        for name, sec in items[:args.top]:
            print(f"  {sec:7.1f}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
