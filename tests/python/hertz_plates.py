"""The approach of a ball squeezed between frictionless plates against Hertz's, substep by substep.

A uniform mesh is too stiff where the contact radius spans one or two surface spacings (small
δ/R); grade it towards the grasp's two contacts, which antipodal reports (`--refine-args GRASPS
SIZE` prints the two `--refine-at` arguments for edges of SIZE metres there):

    meshgen shape ellipsoid --radii 0.025,0.025,0.025 --target-vertices 1000 -o coarse.parquet
    antipodal -i coarse.parquet --count 1 --seed 0 -o g.parquet
    meshgen shape ellipsoid --radii 0.025,0.025,0.025 --target-vertices 1000 \\
        $(python tests/python/hertz_plates.py --refine-args g.parquet 0.0006) -o ball.parquet
    femsim --objects ball.parquet --grasps g.parquet --gripper plates --friction 0 \\
        --youngs 1e6 --substeps 10 -o s.parquet
    python tests/python/hertz_plates.py ball.parquet g.parquet s.parquet [--youngs 1e6 --poisson 0.3]

The approach δ of each contact is how much closer the ball's surface comes to its centre along
the closing axis: its undeformed extent there minus the deformed one, measured from the mean of the
vertices. Between frictionless plates the ball may turn freely, so this is measured without
following any one vertex. Hertz's δ is (3F / (4 E* √R))^(2/3) for the pad force F, E* = E / (1 − ν²),
R the ball's radius.
"""

import argparse
import sys

import numpy as np
import polars as pl

if len(sys.argv) == 4 and sys.argv[1] == "--refine-args":
    contacts = pl.read_parquet(sys.argv[2])["contacts"][0].to_list()
    print(" ".join(f"--refine-at={','.join(f'{x:.6f}' for x in contacts[i:i + 3])}:{sys.argv[3]}" for i in (0, 3)))
    sys.exit(0)

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("objects")
ap.add_argument("grasps")
ap.add_argument("sims")
ap.add_argument("--youngs", type=float, default=1e6)
ap.add_argument("--poisson", type=float, default=0.3)
a = ap.parse_args()

vertices = np.array(pl.read_parquet(a.objects)["vertices"][0].to_list())
pose = np.array(pl.read_parquet(a.grasps)["pose"][0].to_list()).reshape(4, 4)
closing = pose[:3, 1]


def extents(x):
    along = x @ closing
    centre = x.mean(axis=0) @ closing
    return along.max() - centre, centre - along.min()


top0, bottom0 = extents(vertices)
radius = 0.5 * (top0 + bottom0)
e_star = a.youngs / (1 - a.poisson**2)
sims = pl.read_parquet(a.sims).sort("substep")
print(f"{len(vertices)} vertices, R = {radius * 1e3:.2f} mm, E = {a.youngs:g} Pa, ν = {a.poisson}")
for r in sims.iter_rows(named=True):
    top, bottom = extents(vertices + np.array(r["displacement"]))
    approach = 0.5 * ((top0 - top) + (bottom0 - bottom))
    force = float(np.mean(r["finger_force"]))
    hertz = (3 * force / (4 * e_star * np.sqrt(radius))) ** (2 / 3)
    print(
        f"substep {r['substep']:2d} {r['status']}: pad force {force:.2f} N, approach "
        f"{approach * 1e3:.3f} mm, Hertz {hertz * 1e3:.3f} mm, error {100 * (approach / hertz - 1):+.1f} %, "
        f"δ/R {100 * approach / radius:.2f} %"
    )
