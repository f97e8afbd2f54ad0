"""``torch.compile`` of the CPU inference forward with the native kernels as registered operators.

    python benchmarks/compile_native.py [--threads 2] [--calls 5] [--batch 2] [--points 1028] [--full-width]

A D0 network (narrow channels unless ``--full-width``; the layers and the ops are D0's), eval mode,
fixed pooling keep-sets (a compiled forward takes them as inputs, as an exported graph does), no
gradient. It prints:

1. what Dynamo captures (``torch._dynamo.explain``): graphs, graph breaks and their reasons, and
   how many nodes of each FX graph call a ``torch.ops.hspose`` operator (each is one opaque
   node: the fused C kernel runs as the operator's CPU implementation);
2. the compile time of ``torch.compile(fullgraph=True, backend="inductor")`` (a break would be an
   error) and the largest difference of its outputs from eager;
3. eager against compiled, wall milliseconds per call, the median of ``--calls`` interleaved
   calls of each (eager, compiled, eager, ...), both at ``--threads`` torch threads.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from speed_common import load_average, machine_line  # noqa: E402

from hspose import HSPose, HSPoseConfig  # noqa: E402
from hspose.ops import native  # noqa: E402

NARROW = dict(encoder_channels=(16, 16, 32, 32, 32), head_hidden=(32, 16, 16))


def hspose_calls(graph_module: torch.fx.GraphModule) -> Counter:
    """The ``torch.ops.hspose`` operators called by the nodes of one FX graph, with their counts."""
    calls = Counter()
    for node in graph_module.graph.nodes:
        if isinstance(node.target, torch._ops.OpOverload):
            name = node.target._schema.name
        elif isinstance(node.target, torch._ops.OpOverloadPacket):
            name = node.target._qualified_op_name
        else:
            continue
        if name.startswith("hspose::"):
            calls[name] += 1
    return calls


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--calls", type=int, default=5)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--points", type=int, default=1028)
    parser.add_argument("--full-width", action="store_true", help="D0's own channel widths")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not native.available():
        raise SystemExit("no C compiler: the native kernels are not built")
    torch.manual_seed(0)
    model = HSPose(HSPoseConfig.preset("D0", **({} if args.full_width else NARROW))).eval()
    g = torch.Generator().manual_seed(0)
    points = torch.randn(args.batch, args.points, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.7])
    category = torch.arange(args.batch) % 6
    rate = model.config.pool_rate
    keep1 = torch.randperm(args.points, generator=g)[: args.points // rate]
    keep2 = torch.randperm(len(keep1), generator=g)[: len(keep1) // rate]
    neighbors = {"pool1_keep": keep1, "pool2_keep": keep2}

    def forward(p, c):
        out = model(p, c, neighbors=neighbors)
        return out.rotation, out.translation, out.size

    print(machine_line(args.threads, torch.device("cpu")))
    print(f"torch {torch.__version__}; D0 {'full width' if args.full_width else 'narrow'}, batch {args.batch}, "
          f"{args.points} points")
    with torch.no_grad():
        torch._dynamo.reset()
        explanation = torch._dynamo.explain(forward)(points, category)
        print(f"dynamo: {explanation.graph_count} graph(s), {explanation.graph_break_count} graph break(s)")
        for reason in explanation.break_reasons:
            print(f"  break: {reason.reason}")
        for i, graph in enumerate(explanation.graphs):
            calls = hspose_calls(graph)
            nodes = sum(1 for node in graph.graph.nodes if node.op == "call_function")
            listed = ", ".join(f"{name} ×{count}" for name, count in sorted(calls.items())) or "none"
            print(f"  graph {i}: {nodes} call nodes; hspose operators: {listed}")

        torch._dynamo.reset()
        compiled = torch.compile(forward, fullgraph=True, backend="inductor")
        start = time.perf_counter()
        got = compiled(points, category)
        print(f"inductor compile (first call): {time.perf_counter() - start:.1f} s")
        expected = forward(points, category)
        difference = max(float((a - b).abs().max()) for a, b in zip(got, expected))
        print(f"max |compiled − eager| over rotation, translation, size: {difference:.1e}")

        times = {"eager": [], "compiled": []}
        for _ in range(args.calls):
            for name, fn in (("eager", forward), ("compiled", compiled)):
                start = time.perf_counter()
                fn(points, category)
                times[name].append(time.perf_counter() - start)
    eager, fast = (statistics.median(times[n]) * 1e3 for n in ("eager", "compiled"))
    print(f"wall ms per call (median of {args.calls} interleaved): eager {eager:.1f}, compiled {fast:.1f} "
          f"(compiled/eager {fast / eager:.2f}); load average after: {load_average()}")


if __name__ == "__main__":
    main()
