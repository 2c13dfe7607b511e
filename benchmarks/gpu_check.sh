#!/usr/bin/env bash
# GPU readiness check for one lent NVIDIA H100/H200 (torch CUDA), in well under 10 minutes; prints one
# markdown table:
#   * the torch CUDA pair engine (lerobot_class/pairs/torch_dtw.py) against the exact numba engine on
#     30k frames of smooth 10-D actions (benchmarks/pair_cache.py's data), identical pairs asserted;
#   * CUDA pair throughput: all N(N-1)/2 pairs per second of the whole engine, and of its float64 DP alone;
#   * class_knn training samples/s at batch 160 on 96x96 images, fp32 and bf16 (benchmarks/train_speed.py).
#
#   benchmarks/gpu_check.sh             # needs CUDA: exits 1, loudly, without it
#   benchmarks/gpu_check.sh --dry-run   # the same code paths on the CPU at tiny sizes (a minute or two)
#
# Run from the project's virtual environment (PYTHON overrides the interpreter).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
MODE=cuda
case "${1:-}" in
  "") ;;
  --dry-run) MODE=dry ;;
  *) echo "usage: $0 [--dry-run]" >&2; exit 2 ;;
esac

if [[ $MODE == cuda ]]; then
  if ! "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)'; then
    echo "gpu_check: CUDA IS NOT AVAILABLE (torch.cuda.is_available() is False): no GPU check was run." >&2
    "$PY" -c 'import torch; print("torch", torch.__version__, "built for CUDA", torch.version.cuda)' >&2 || true
    exit 1
  fi
  DEVICE=cuda
  TRAIN_ARGS=(--device cuda --batch-size 160 --quality-steps 0 --steps 20 --threads 8)
else
  DEVICE=cpu
  TRAIN_ARGS=(--quick --device cpu --quality-steps 0 --threads 2)
fi

WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
START=$SECONDS

PYTHONPATH=benchmarks "$PY" - "$MODE" "$WORK/pairs.tsv" <<'PYTHON'
"""Pairs: torch engine on the device vs the numba engine, identical pairs asserted; DP throughput."""
import sys
import time

import numba
import numpy as np
import torch

from pair_cache import smooth_trajectories

from lerobot_class.pairs import action_windows, num_positives  # noqa: E402
from lerobot_class.pairs.numba_dtw import numba_positive_pairs  # noqa: E402
from lerobot_class.pairs.torch_dtw import pairwise_dtw, torch_positive_pairs  # noqa: E402

mode, out = sys.argv[1], sys.argv[2]
device = torch.device("cuda" if mode == "cuda" else "cpu")
n, dim, horizon, quantile = (30_000, 10, 16, 0.025) if mode == "cuda" else (400, 10, 16, 0.025)
block = None if mode == "cuda" else 64


def sync() -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


actions, episodes = smooth_trajectories(n, dim, seed=dim)
w = action_windows(actions, episodes, horizon)
m = num_positives(len(w), quantile)
total = n * (n - 1) // 2
small = w[:200]  # compile numba / initialise CUDA outside the timings
numba_positive_pairs(small, num_positives(len(small), quantile), sample_size=1_000)
torch_positive_pairs(small, num_positives(len(small), quantile), device=device, sample_size=1_000)

t0 = time.perf_counter()
ref = numba_positive_pairs(w, m)
numba_s = time.perf_counter() - t0
sync()
t0 = time.perf_counter()
got = torch_positive_pairs(w, m, device=device, block=block)
sync()
torch_s = time.perf_counter() - t0
same = bool(np.array_equal(ref.i, got.i) and np.array_equal(ref.j, got.j))
close = bool(np.allclose(ref.distance, got.distance, rtol=1e-9, atol=1e-12))
if not (same and close):
    bad = int(np.argmax((ref.i != got.i) | (ref.j != got.j))) if not same else -1
    sys.exit(f"gpu_check: torch ({device}) and numba pairs DIFFER (same i/j: {same}, distances close: {close}, "
             f"first differing rank {bad}).")

x = torch.as_tensor(w, dtype=torch.float64, device=device)
rows = 1024 if mode == "cuda" else 32
pairwise_dtw(x[:rows], x[: min(n, 4 * rows)], dtype=torch.float64)  # warm
sync()
t0 = time.perf_counter()
pairwise_dtw(x[:rows], x, dtype=torch.float64)
sync()
dp_s = time.perf_counter() - t0
name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (dry run)"
setting = f"N={n:,}, A={dim}, H={horizon}, q={quantile}, m={m:,}"
with open(out, "w") as f:
    f.write(f"torch engine ({name}) vs numba\t{setting}\tidentical pairs: yes; torch {torch_s:.2f} s, "
            f"numba {numba_s:.2f} s ({numba.get_num_threads()} CPU threads)\n")
    f.write(f"pair throughput, whole engine ({device.type})\tall {total / 1e6:.3g} M pairs\t"
            f"{total / torch_s / 1e6:.3g} Mpairs/s (numba: {total / numba_s / 1e6:.3g} Mpairs/s)\n")
    f.write(f"pair throughput, float64 DP only ({device.type})\t{rows} x {n:,} pairs\t"
            f"{rows * n / dp_s / 1e6:.3g} Mpairs/s\n")
PYTHON

"$PY" benchmarks/train_speed.py "${TRAIN_ARGS[@]}" --out "$WORK/train.md" > "$WORK/train.log" 2>&1 || {
  echo "gpu_check: benchmarks/train_speed.py failed:" >&2
  tail -n 40 "$WORK/train.log" >&2
  exit 1
}

"$PY" - "$WORK/pairs.tsv" "$WORK/train.md" "$MODE" "$((SECONDS - START))" <<'PYTHON'
"""One table: the pair rows, then training samples/s fp32 vs bf16 at the full image size."""
import sys

pairs, train, mode, seconds = sys.argv[1:]
rows = [line.rstrip("\n").split("\t") for line in open(pairs)]
table = {}
for line in open(train):
    cells = [c.strip() for c in line.strip().strip("|").split("|")]
    if len(cells) > 3 and "preset" not in cells[0] and cells[1] in ("fp32+crop+CL", "bf16+crop+CL"):
        table[cells[1]] = (cells[0], float(cells[2]))
if set(table) != {"fp32+crop+CL", "bf16+crop+CL"}:
    sys.exit(f"gpu_check: could not read the training rows from {train}")
size, fp32 = table["fp32+crop+CL"]
_, bf16 = table["bf16+crop+CL"]
batch = "160" if mode == "cuda" else "16 (quick)"
rows.append([f"class_knn training, fp32 ({mode})", f"batch {batch}, {size}", f"{fp32:.1f} samples/s"])
rows.append([f"class_knn training, bf16 ({mode})", f"batch {batch}, {size}",
             f"{bf16:.1f} samples/s ({bf16 / fp32:.2f}x fp32)"])
print("| check | setting | result |")
print("|---|---|---|")
for row in rows:
    print("| " + " | ".join(row) + " |")
note = "" if mode == "cuda" else " DRY RUN on the CPU at tiny sizes: the numbers say nothing about a GPU."
print(f"\ntotal {seconds} s; training = lerobot-train's update_policy, crop + channels_last (train_speed.py).{note}")
PYTHON
