"""Make the part label file ``models/base/parts.npz`` from the base head (thesis section 4.1).

    python scripts/make_parts.py [--out models/base/parts.npz] [--preview parts.png]

Parts are landmark-seeded heat-geodesic regions (see ``pipeline.model.parts``); the radii are
in units of the inter-ocular distance, so the same script works on another base mesh.
"""
from __future__ import annotations

import argparse
import logging

import numpy as np

from pipeline.model.parts import PARTS_FILE, make_parts, part_colors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(PARTS_FILE))
    ap.add_argument("--preview", help="write a PNG with front and side views")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    parts = make_parts()
    parts.save(args.out)
    print(f"wrote {args.out}: " + ", ".join(f"{n} {int((parts.label == p).sum())}" for p, n in enumerate(parts.names)))
    if args.preview:
        from pipeline.core.report import encode_png
        from pipeline.model.views import colored_views
        from pipeline.face.base_model import load_base

        img = colored_views(load_base().vertices, load_base().faces, part_colors(parts))
        open(args.preview, "wb").write(encode_png(img))


if __name__ == "__main__":
    main()
