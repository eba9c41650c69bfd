"""Helpers for the tests that run Snakemake builds (workflow, SLURM): seeding a build's ``out``
with per-scan outputs of another build, so a test runs only the rules it is about."""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

# A scan's own folders in a build's ``out``: everything its per-scan rules write (and their logs).
PER_SCAN_DIRS = ("data/scans", "data/ground_truth", "clean", "landmarks", "wrap", "texture", "stabilize", "export")


def seed_scans(src: Path, dst: Path, scans, stages=PER_SCAN_DIRS) -> None:
    """Copy the per-scan outputs of ``scans`` from one build's ``out`` into another's, as if their
    jobs had just run there: the absolute paths the records hold are rewritten to the new ``out``,
    and the files get times from now on in their original order (Snakemake's mtime check finds
    the per-scan jobs up to date, while the rules that gather them: reports, models, the
    summary, see new inputs and run). The shared ``demo_build`` already ran every per-scan rule
    on these scans; the tests that seed them are about what a build does around them."""
    pairs = []
    for s in scans:
        for stage in stages:
            if (src / stage / s).is_dir():
                pairs += [(f, dst / f.relative_to(src)) for f in (src / stage / s).rglob("*") if f.is_file()]
        pairs += [(f, dst / f.relative_to(src)) for f in src.glob(f"logs/*/{s}.log")]
    # Times: in the source's order, 1 ms apart from now on (newer than everything the earlier
    # builds in ``dst`` wrote, and older than anything a job of the next build writes).
    pairs.sort(key=lambda p: p[0].stat().st_mtime_ns)
    now = time.time_ns()
    for i, (f, g) in enumerate(pairs):
        g.parent.mkdir(parents=True, exist_ok=True)
        if f.suffix == ".json":
            g.write_text(f.read_text().replace(str(src), str(dst)))
        else:
            shutil.copyfile(f, g)
        t = now + i * 10**6
        os.utime(g, ns=(t, t))
