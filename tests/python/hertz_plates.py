"""The approach of a ball squeezed between frictionless plates against Hertz's, substep by substep.

    meshgen shape ellipsoid --radii 0.025,0.025,0.025 --target-vertices 6000 -o ball.parquet
    antipodal -i ball.parquet --count 1 --seed 0 -o g.parquet
    femsim --objects ball.parquet --grasps g.parquet --gripper plates --friction 0 \
        --youngs 1e6 --substeps 10 -o s.parquet
    python tests/python/hertz_plates.py ball.parquet g.parquet s.parquet [--youngs 1e6 --poisson 0.3]

The approach δ of each contact is the inward displacement of the ball's two poles along the
closing axis (the ball's centre stays put by symmetry); Hertz's is (3F / (4 E* √R))^(2/3) for the
pad force F, E* = E / (1 − ν²), R the ball's radius.
"""

import argparse

import numpy as np
import polars as pl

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
along = vertices @ closing
top, bottom = np.argmax(along), np.argmin(along)
radius = 0.5 * (along[top] - along[bottom])
e_star = a.youngs / (1 - a.poisson**2)
sims = pl.read_parquet(a.sims).sort("substep")
print(f"{len(vertices)} vertices, R = {radius * 1e3:.2f} mm, E = {a.youngs:g} Pa, ν = {a.poisson}")
for r in sims.iter_rows(named=True):
    u = np.array(r["displacement"])
    approach = 0.5 * (-(u[top] @ closing) + u[bottom] @ closing)
    force = float(np.mean(r["finger_force"]))
    hertz = (3 * force / (4 * e_star * np.sqrt(radius))) ** (2 / 3)
    print(
        f"substep {r['substep']:2d} {r['status']}: pad force {force:.2f} N, approach "
        f"{approach * 1e3:.3f} mm, Hertz {hertz * 1e3:.3f} mm, error {100 * (approach / hertz - 1):+.1f} %, "
        f"δ/R {100 * approach / radius:.2f} %"
    )
