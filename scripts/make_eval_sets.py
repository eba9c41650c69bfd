#!/usr/bin/env python3
"""Write evaluation sets (``pipeline.data.sources``) to a folder, one sub-folder per set and seed.

    scripts/make_eval_sets.py [--out ROOT] [--sets ict_expression surrey ...] [--n 3]
                              [--seed dev|report|INT] [--clean]

Writes ``OUT/<set>-<seed>/{scans,ground_truth}/<id>/...`` (made only when missing) and prints
the time per scan and the raw vertex counts. Sets whose source data is absent (the Surrey model,
the MeshMonk face in ``../shared``) are skipped with a message. The Surrey model is
non-commercial: never write these folders into the repository.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    from pipeline.core.status import read_status
    from pipeline.data.sources import (DEV_SEED, EVAL_SETS, REPORT_SEED, ensure_clean, eval_set_dir, make_eval_set,
                                       set_available)

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None,
                    help="folder for the sets (default: $SCAN3DMM_EVALSETS or /tmp/scan3dmm-evalsets)")
    ap.add_argument("--sets", nargs="*", default=list(EVAL_SETS), choices=list(EVAL_SETS))
    ap.add_argument("--n", type=int, default=3, help="scans per set (meshmonk has one)")
    ap.add_argument("--seed", default="dev", help="dev, report or an integer")
    ap.add_argument("--clean", action="store_true", help="also run the clean stage into <set>/clean/<id>")
    args = ap.parse_args(argv)
    seed = {"dev": DEV_SEED, "report": REPORT_SEED}.get(args.seed)
    seed = int(args.seed) if seed is None else seed
    out = eval_set_dir("x", 0, args.out).parent.resolve()
    if out == ROOT or ROOT in out.parents:
        ap.error(f"--out {out} is inside the repository: evaluation scans (Surrey-derived) must stay outside")
    print(f"{'set':<18} {'scan':<5} {'unit':<4} {'vertices':>9} {'seconds':>8}  file")
    for name in args.sets:
        if not set_available(name):
            print(f"{name:<18} skipped: source data absent")
            continue
        t = time.perf_counter()
        dirs = make_eval_set(name, eval_set_dir(name, seed, out), args.n, seed=seed)
        if args.clean:
            ensure_clean(dirs)
        for d in dirs:
            st = read_status(d / "status.json")
            print(f"{name:<18} {d.name:<5} {st.metrics.get('unit', '?'):<4} {st.metrics.get('n_vertices', 0):>9} "
                  f"{st.seconds:>8.1f}  {d / st.outputs['mesh']}")
        print(f"{name:<18} total {time.perf_counter() - t:.1f} s (reused scans count ~0)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
