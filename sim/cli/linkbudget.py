"""``sim linkbudget SCENE``: sensor sizing (max range, footprint, Table 4-1 rows)."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from sim.scene import load_scene
from sim.sensor.sizing_tables import (
    DESIGN_ALBEDO,
    DESIGN_INCIDENCE_DEG,
    footprint_table,
    format_report,
    max_range_table,
    plot_footprint,
    plot_max_range,
    requirements_check,
)
from sim.setup import resolve_setup


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return [None if not np.isfinite(v) else float(v) for v in obj.ravel()] if obj.ndim == 1 else \
            [_jsonable(r) for r in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def cmd_linkbudget(args) -> int:
    scene = load_scene(args.scene)
    for flag, v, ok, allowed in (("--p-detect", args.p_detect, 0.0 < args.p_detect < 1.0, "(0, 1)"),
                                 ("--design-albedo", args.design_albedo, 0.0 < args.design_albedo <= 1.0, "(0, 1]"),
                                 ("--design-incidence-deg", args.design_incidence_deg,
                                  0.0 <= args.design_incidence_deg < 90.0, "[0, 90)")):
        if not ok:
            print(f"error: {flag} {v!r}: allowed {allowed}", file=sys.stderr)
            return 2
    out = Path(args.out) if args.out else Path(scene.output.dir).parent / f"{scene.name}_linkbudget"
    out.mkdir(parents=True, exist_ok=True)
    setup = resolve_setup(scene)  # resolved once; every table takes it
    mr = max_range_table(setup, p_detect=args.p_detect)
    fp = footprint_table(setup)
    rows = requirements_check(setup, p_detect=args.p_detect, design_albedo=args.design_albedo,
                              design_incidence_deg=args.design_incidence_deg)
    text = format_report(setup, mr, fp, rows)
    print(text)
    (out / "linkbudget.txt").write_text(text + "\n")
    data = {"max_range": {k: _jsonable(v) for k, v in asdict(mr).items()},
            "footprint": {k: _jsonable(v) for k, v in asdict(fp).items()},
            "requirements": [{k: _jsonable(v) for k, v in asdict(r).items()} for r in rows]}
    (out / "linkbudget.json").write_text(json.dumps(data, indent=1) + "\n")
    p1 = plot_max_range(mr, out / "max_range_vs_incidence.png")
    p2 = plot_footprint(fp, out / "footprint_vs_range.png")
    print(f"\noutputs: {out / 'linkbudget.txt'}, {out / 'linkbudget.json'}, {p1}, {p2}")
    return 0


def add_parser(sub) -> None:
    """Add ``linkbudget SCENE [--out DIR] [--p-detect P]`` to the ``sim`` command line."""
    p = sub.add_parser("linkbudget", help="max range vs albedo/incidence, footprint vs DEM pixel, Table 4-1 flags",
                       description="Size the scene's lidar: link-budget maximum range vs albedo and incidence, "
                                   "footprint vs the 5/10/20/30/60 m DEM pixels, and the seed's Table 4-1 rows.")
    p.add_argument("scene", type=Path)
    p.add_argument("--out", help="output folder (default: <output.dir>/../<name>_linkbudget)")
    p.add_argument("--p-detect", type=float, default=0.99, help="first-return detection probability [0.99]")
    p.add_argument("--design-albedo", type=float, default=DESIGN_ALBEDO,
                   help=f"lowest albedo for the max-range row [{DESIGN_ALBEDO}]")
    p.add_argument("--design-incidence-deg", type=float, default=DESIGN_INCIDENCE_DEG,
                   help=f"steepest incidence for the max-range row [{DESIGN_INCIDENCE_DEG}]")
    p.set_defaults(func=cmd_linkbudget)
