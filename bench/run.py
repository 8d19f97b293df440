"""``make bench``: the kernel, pipeline and scale benchmarks, in one run, written as JSON and charts.

Figures are reported as ratios measured in the same run (our kernel against scipy's per-pixel
least squares; 2 workers against 1; the pipeline's rate against the kernel's), because the
machines are shared and noisy.

Usage: ``python -m bench.run -o bench-results [--quick]``
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results", help="output folder")
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    parser.add_argument("--only",
                        choices=["kernel", "search", "pipeline", "integrity", "calibrate", "scale",
                                 "throughput", "chain"],
                        help="run one benchmark")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from bench import calibrate, chain, integrity, kernel, pipeline, scale, search, throughput

    summary = {
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": __import__("os").cpu_count()},
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "quick": args.quick,
    }
    if args.only in (None, "kernel"):
        summary["kernel"] = kernel.run(out, quick=args.quick)
    if args.only in (None, "search"):
        # the paper fit's fast (default) and thorough searches: held-out accuracy and rate
        summary["search"] = search.run(out, quick=args.quick)["summary"]
    if args.only in (None, "pipeline"):
        summary["pipeline"] = pipeline.run(out, quick=args.quick)
    if args.only in (None, "integrity"):
        summary["integrity"] = integrity.run(out, quick=args.quick)
    if args.only in (None, "calibrate"):
        summary["calibrate"] = calibrate.run(out, quick=args.quick)
    if args.only in (None, "throughput"):
        summary["throughput"] = throughput.run(out, quick=args.quick)["ratios"]
    if args.only in (None, "scale"):
        # time and peak memory of every command against megapixels (1 to 100 MP; long on 2 cores)
        sizes, fits = ([0.25, 1], [0.25]) if args.quick else ([1, 4, 16, 64, 100], [1, 4, 16])
        summary["scale"] = scale.run(out, sizes_mp=sizes, fit_sizes_mp=fits)["summary"]
    if args.only in (None, "chain"):
        # ingest to publish as a user runs it, 1 to 100 MP (about 25 GB of temporary disk at 100 MP)
        sizes = chain.QUICK_SIZES_MP if args.quick else chain.SIZES_MP
        summary["chain"] = chain.run(out, sizes_mp=sizes)["summary"]
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    print(f"bench: results in {out}/ (summary.json and one JSON + chart per benchmark)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
