"""Run every benchmark and write its figures to OUT/*.json (default runs/bench)."""
from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

MODULES = ["bench.sampling", "bench.training", "bench.data", "bench.rollout", "bench.grasp", "bench.grasp_model",
           "bench.score", "bench.coupling"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("runs/bench"))
    ap.add_argument("--only", nargs="*", help="module names, e.g. sampling data")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name in MODULES:
        if args.only and name.split(".")[-1] not in args.only:
            continue
        mod = importlib.import_module(name)
        figures = mod.run(args.out)
        path = args.out / f"{name.split('.')[-1]}.json"
        path.write_text(json.dumps(figures, indent=2) + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
