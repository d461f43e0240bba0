"""A/B of one forward benchmark row between this checkout and another revision.

    python benchmarks/ab.py --base HEAD~3                   # the paper row, 3 pairs
    python benchmarks/ab.py --base v0.1.0 --row realistic --pairs 5

The other revision is checked out into a temporary ``git worktree`` (removed at the end);
each pair runs ``benchmarks/row.py`` of this checkout twice, in fresh processes, once
importing the other revision's ``jaxvs`` and once this one's, alternately (A, B, A, B, ...)
so that both see the same load on a shared machine. Printed: every pair's run-steps/s and
compile time, the best of each side and their ratio. A row that the other revision cannot
run (a scenario it does not have) is reported as such.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _run(src: Path, args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src))
    cmd = [sys.executable, str(HERE / "row.py"), "--row", args.row, "--batch", str(args.batch),
           "--steps", str(args.steps), "--dtype", args.dtype, "--reps", str(args.reps)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=src)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", required=True, help="the other revision (any git rev)")
    ap.add_argument("--row", default="paper", help="row of benchmarks/row.py (default paper)")
    ap.add_argument("--pairs", type=int, default=3, help="A/B pairs (default 3)")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--reps", type=int, default=2, help="timed calls per process (best kept)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="jaxvs-ab-") as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base),
                        args.base], check=True, capture_output=True)
        try:
            rows = []
            for i in range(args.pairs):
                a, b = _run(base, args), _run(ROOT, args)
                rows.append((a, b))
                fmt = lambda r: (f"{r['run_steps_per_s']:.3e} run-steps/s, compile "  # noqa
                                 f"{r['compile_s']:.1f} s" if "error" not in r
                                 else f"n/a ({r['error']})")
                print(f"pair {i + 1}: base {fmt(a)} | this {fmt(b)}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(base)], capture_output=True)
    ok = [(a, b) for a, b in rows if "error" not in a and "error" not in b]
    info = next((b for _, b in rows if "error" not in b), {})
    print(f"row {args.row}: {info.get('device', '?')}, batch {args.batch}, {args.steps} steps, "
          f"{args.dtype}, {info.get('devices', '?')} device(s)")
    if ok:
        best_a = max(a["run_steps_per_s"] for a, _ in ok)
        best_b = max(b["run_steps_per_s"] for _, b in ok)
        print(f"best: base {best_a:.3e}, this {best_b:.3e} run-steps/s; this / base = "
              f"{best_b / best_a:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
