"""Run every benchmark and write benchmarks/results.json and the results table in benchmarks/README.md.

    make bench            (or: python benchmarks/run_all.py [--quick])
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from common import put_block
import bench_attention
import bench_fusion
import bench_pipeline
import bench_ray
import bench_streaming
from results_table import TABLE_END, TABLE_START, table

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main() -> None:
    quick = "--quick" in sys.argv
    att, pipe = bench_attention.main(quick), bench_pipeline.main(quick)
    old = json.loads((HERE / "results.json").read_text()) if (HERE / "results.json").exists() else {}
    (HERE / "results.json").write_text(json.dumps({**old, "attention": att, "pipeline": pipe}, indent=1))
    md = table(att, pipe)
    readme = HERE / "README.md"
    text = readme.read_text() if readme.exists() else ""
    text = put_block(text, TABLE_START, TABLE_END, md)
    if "inputs" in pipe.get("fusion", {}):  # the fusion table from the very run the results table's rows read
        text = put_block(text, bench_fusion.START, bench_fusion.END, bench_fusion.table(pipe["fusion"]))
    readme.write_text(text)
    print(md)
    # long videos (300 vs 1200 frames; the paper-scale row: python benchmarks/bench_streaming.py --paper)
    streaming = bench_streaming.main(quick)
    kept = [r for r in old.get("streaming", {}).get("rows", []) if tuple(r["size"]) == bench_streaming.PAPER[1]]
    streaming["rows"] += kept  # a paper-scale row measured earlier stays, with its own date in results.json
    bench_streaming.write(streaming)
    try:  # the Ray executor beside the sequential run (needs the ray extra)
        import ray  # noqa: F401
    except ImportError:
        print("ray not installed: the Ray row is not rerun")
    else:
        bench_ray.write(bench_ray.run())


if __name__ == "__main__":
    main()
