"""The pair cache's first build after an install: numba compiles on first use, so it times compile + compute.

A fresh install has no numba cache, so the first `lerobot-train` (the quickstart's) pays the compile of every
kernel its build calls. Each variant runs in its own process with an empty NUMBA_CACHE_DIR: a cold build,
then the same build again in that process (warm: what every later build costs). "before" forces the path
small datasets took until 2026-12-21 (a 200k-pair sample plan, the tile pass, the numba selection); "now" is
the default (every pair through the plan's kernel up to `planning.EXHAUSTIVE_PAIRS`, numpy selection up to
`smallest.NUMPY_CANDIDATES`). Both must give the same pairs; the ratios are against "before" in the same run.

    python benchmarks/first_build.py                  # 2.5k frames (the quickstart's FetchPush size), 4-D
    python benchmarks/first_build.py --quick --out t.md   # 400 frames (still two cold compiles: ~40 s)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from common import machine

CHILD = """
import json, time
import numpy as np
from pair_cache import smooth_trajectories
from lerobot_class.pairs import action_windows, num_positives, planning, smallest
from lerobot_class.pairs.numba_dtw import numba_positive_pairs

actions, episodes = smooth_trajectories({n}, {dim}, seed=0, lengths=(15, 35))
w = action_windows(actions, episodes, 16)
m = num_positives(len(w), {quantile})
kwargs = {{}}
if {before}:
    smallest.NUMPY_CANDIDATES = 0
    kwargs["sample_size"] = planning.SAMPLE_PAIRS
times = []
for _ in range(2):
    t = time.perf_counter()
    pairs = numba_positive_pairs(w, m, **kwargs)
    times.append(time.perf_counter() - t)
np.savez({out!r}, i=pairs.i, j=pairs.j, distance=pairs.distance, weight=pairs.weight)
print(json.dumps({{"cold_s": times[0], "warm_s": times[1], "frames": len(w), "positives": len(pairs)}}))
"""


def run_variant(name: str, args: argparse.Namespace, tmp: Path) -> dict:
    out = tmp / f"{name}.npz"
    code = CHILD.format(
        n=args.n, dim=args.dim, quantile=args.quantile,
        before=name == "before", out=str(out),
    )  # fmt: skip
    bench = str(Path(__file__).absolute().parent)  # the child imports pair_cache from here
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp / f"numba-{name}"), "PYTHONPATH": bench}
    done = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
    return {**json.loads(done.stdout.strip().splitlines()[-1]), "pairs": dict(np.load(out))}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n", type=int, default=2500, help="frames")
    parser.add_argument("--dim", type=int, default=4, help="action dimensions")
    parser.add_argument("--quantile", type=float, default=0.05)
    parser.add_argument("--quick", action="store_true", help="400 frames, 2-D")
    parser.add_argument("--out", type=Path, help="also write the table (markdown) here")
    args = parser.parse_args()
    if args.quick:
        args.n, args.dim = 400, 2
    with tempfile.TemporaryDirectory() as tmp:
        results = {name: run_variant(name, args, Path(tmp)) for name in ("before", "now")}
    before, now = results["before"], results["now"]
    same = all(np.array_equal(before["pairs"][k], now["pairs"][k]) for k in before["pairs"])
    lines = [
        f"{machine()}; {now['frames']} frames, "
        f"{args.dim}-D, quantile {args.quantile}: {now['positives']} positives; same pairs: {same}",
        "",
        "| path | first build s (compile + compute) | later build s | first-build ratio |",
        "|---|---:|---:|---:|",
        *(
            f"| {name} | {r['cold_s']:.1f} | {r['warm_s']:.2f} | {before['cold_s'] / r['cold_s']:.1f}x |"
            for name, r in results.items()
        ),
    ]
    print("\n".join(lines))
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    if not same:
        raise SystemExit("The two paths gave different pairs.")


if __name__ == "__main__":
    main()
