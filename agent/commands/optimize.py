"""``magicmap optimize IN --out OUT.g2o [--json]``: solve a 2D pose-graph file with SPA.

Reads g2o, TORO or iSAM (detected from the records), holds the first pose fixed (the gauge),
runs the sparse Levenberg-Marquardt optimiser and writes the optimised graph as g2o. Prints cost
before and after (0.5 * sum r^T Omega r, gtsam's ``graph.error``), iterations and seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("optimize", help="optimise a g2o / TORO / iSAM 2D pose graph (SPA)")
    p.add_argument("input", type=Path, help="pose-graph file (g2o, TORO or iSAM 2D)")
    p.add_argument("--out", type=Path, default=None, help="write the optimised graph as g2o")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--max-iterations", type=int, default=100)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from agent.io.posegraph_files import PoseGraphFormatError, ReadReport, read_posegraph
    from agent.mapbuilder.optimizer import GraphError, SpaOptimizer, SpaOptions

    report = ReadReport()
    t0 = time.perf_counter()
    try:
        graph = read_posegraph(args.input, report)
    except OSError as exc:
        print(f"magicmap optimize: cannot read {args.input}: {exc.strerror}", file=sys.stderr)
        return 2
    except (PoseGraphFormatError, GraphError) as exc:
        print(f"magicmap optimize: {exc}", file=sys.stderr)
        return 2
    read_s = time.perf_counter() - t0
    if len(graph) == 0:
        print(f"magicmap optimize: {args.input} has no poses", file=sys.stderr)
        return 2
    graph.set_fixed(graph.keys()[0])
    res = SpaOptimizer(SpaOptions(max_iterations=args.max_iterations)).optimize(graph)
    if args.out is not None:
        from agent.io.posegraph_files import write_g2o

        write_g2o(graph, args.out)
    figures = {
        "cost_before": res.cost_before,
        "cost_after": res.cost_after,
        "iterations": res.iterations,
        "seconds": res.seconds,
        "converged": res.converged,
        "factorizations": res.solves,
        "nodes": len(graph),
        "edges": graph.num_edges,
        "priors": graph.num_priors,
        "format": report.format,
        "skipped": report.skipped,
        "read_seconds": read_s,
        "message": res.message,
    }
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"{args.input} ({report.format}): {len(graph)} poses, {graph.num_edges} "
              f"constraints, {graph.num_priors} priors"
              + (f"; skipped {report.skipped}" if report.skipped else ""))
        print(f"cost_before {res.cost_before:.9g}")
        print(f"cost_after  {res.cost_after:.9g}")
        print(f"iterations  {res.iterations} ({res.solves} factorisations; {res.message})")
        print(f"seconds     {res.seconds:.4f}")
        if args.out is not None:
            print(f"wrote {args.out}")
    return 0 if res.converged else 1
