"""The native kernel-response forward against torch.compile's inductor kernel for the same expression.

    python benchmarks/bench_compile.py [--threads 2] [--rounds 5]

conv1's shape at batch 16 (16·1028 rows, k = 10, S·C = 896), no gradient, no winners: the plain
expression max_j relu(d_j · K) · support[idx_j] compiled with ``torch.compile(dynamic=False)``
(compile time printed), timed interleaved with ``hspose.ops.sparse_max.kernel_response_max`` in
CPU time (both use every thread). Prints the median CPU ms of each and their largest difference.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from hspose.ops import native  # noqa: E402
from hspose.ops.graph import neighbor_directions  # noqa: E402
from hspose.ops.knn import knn_indices  # noqa: E402
from hspose.ops.sparse_max import flat_rows, kernel_response_max  # noqa: E402


def plain(directions, kernel, flat, support):
    theta = directions[..., 0:1] * kernel[0] + directions[..., 1:2] * kernel[1] + directions[..., 2:3] * kernel[2]
    return (theta.relu() * support[flat]).amax(dim=1)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not native.available():
        raise SystemExit("no C compiler: the native kernels are not built")
    b, n, k, sc = 16, 1028, 10, 896
    g = torch.Generator().manual_seed(0)
    points = torch.randn(b, n, 3, generator=g)
    idx = knn_indices(points, k)
    directions = neighbor_directions(points, idx)
    kernel = F.normalize(torch.randn(3, sc, generator=g), dim=0)
    support = torch.randn(b, n, sc, generator=g)
    flat, flat_dirs, flat_support = flat_rows(idx, n), directions.reshape(b * n, k, 3), support.reshape(b * n, sc)
    compiled = torch.compile(plain, dynamic=False)
    start = time.perf_counter()
    ref = compiled(flat_dirs, kernel, flat, flat_support)
    print(f"torch {torch.__version__}, {args.threads} threads; inductor compile {time.perf_counter() - start:.1f} s")
    ours = kernel_response_max(directions, kernel, idx, support).reshape(b * n, sc)
    times = {"inductor": [], "native": []}
    for _ in range(args.rounds):
        start = time.process_time()
        compiled(flat_dirs, kernel, flat, flat_support)
        times["inductor"].append(time.process_time() - start)
        start = time.process_time()
        kernel_response_max(directions, kernel, idx, support)
        times["native"].append(time.process_time() - start)
    medians = {name: statistics.median(v) * 1e3 for name, v in times.items()}
    print(f"CPU ms per call (median of {args.rounds}): inductor {medians['inductor']:.1f}, "
          f"native {medians['native']:.1f}; max |difference| {float((ref - ours).abs().max()):.1e}")


if __name__ == "__main__":
    main()
