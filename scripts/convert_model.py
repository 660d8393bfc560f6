"""Converts the source model (skeleton XML, muscle XML, condition ranges CSV) into the project's USD asset.

Usage::

    python scripts/convert_model.py [--skeleton ../shared/model/skeleton_v11.xml] [--muscles ...]
                                    [--ranges ...] [--out assets/usd/gaitwarp_model.usda]

Relative defaults resolve against the repository root (the folder above ``scripts/``); the source files live
in ``<repo>/../shared/model``. The asset layout is documented in :mod:`gaitwarp.sim.usd_asset`.
"""

from __future__ import annotations

import argparse
import os
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOURCE_DIR = os.path.join(REPO_ROOT, "..", "shared", "model")
sys.path.insert(0, REPO_ROOT)  # run from a checkout without installing the package

from gaitwarp.sim.source_xml import ModelFileError, read_source_model  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset, write_usd_asset  # noqa: E402

MAX_ASSET_BYTES = 5 * 1024 * 1024
"""The committed asset must stay small."""


def main(argv: list[str] | None = None) -> int:
    """Parses the arguments, writes the asset, reloads it as a check and prints a one-line summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skeleton", default=os.path.join(SOURCE_DIR, "skeleton_v11.xml"),
                        help="skeleton XML (default: <repo>/../shared/model/skeleton_v11.xml)")
    parser.add_argument("--muscles", default=os.path.join(SOURCE_DIR, "muscle_v6.xml"),
                        help="muscle XML (default: <repo>/../shared/model/muscle_v6.xml)")
    parser.add_argument("--ranges", default=os.path.join(SOURCE_DIR, "condition_ranges.csv"),
                        help="condition ranges CSV (default: <repo>/../shared/model/condition_ranges.csv)")
    parser.add_argument("--out", default=os.path.join(REPO_ROOT, "assets", "usd", "gaitwarp_model.usda"),
                        help="output .usda (default: <repo>/assets/usd/gaitwarp_model.usda)")
    args = parser.parse_args(argv)

    try:
        spec = read_source_model(args.skeleton, args.muscles, args.ranges)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        write_usd_asset(spec, args.out)
        load_usd_asset(args.out)  # the loader's consistency checks, on what was just written
    except (ModelFileError, NotImplementedError) as e:
        print(f"convert_model: {e}", file=sys.stderr)
        return 1
    size = os.path.getsize(args.out)
    print(f"{os.path.relpath(args.out)}: {spec.body_count} bodies, {spec.dof_count} DoF, {spec.muscle_count} muscles, "
          f"{spec.waypoint_count} waypoints, {spec.total_mass:.3f} kg, {size / 1024:.1f} KiB")
    if size > MAX_ASSET_BYTES:
        print(f"convert_model: {args.out} is {size} bytes, over the {MAX_ASSET_BYTES}-byte limit", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
