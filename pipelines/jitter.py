"""How far a perfect model could rank: femsim against itself under small grasp errors.

  jitter.py grasps IN OUT --shift M [--seed N]
      a copy of the `grasps` table IN with every hand pose moved by M metres in a random direction
      across the closing axis (in the plane of the hand's x and z axes; a move along the closing
      axis y is undone by first contact), one direction per grasp drawn from the seed
  jitter.py as-preds SIMS OUT
      the rows of a `sims` table whose status is `ok` as a `preds` table (split `test`), so that
      `evaluate` scores one femsim run against another

`make demo-ceiling` runs femsim on the demo's fresh grasps moved by 0.5 mm and scores it against
femsim on the grasps themselves: the per-group tau a model could reach if it were as exact as the
simulator up to a positioning error of that size (README, "Why the Q_def scatter bends").
"""

import argparse
import os
import sys

import numpy as np
import polars as pl


def fail(msg):
    print(f"jitter.py: error: {msg}", file=sys.stderr)
    sys.exit(2)


def read(path, columns):
    try:
        t = pl.read_parquet(path)
    except Exception as e:  # noqa: BLE001 - any reader failure is bad input
        fail(f"reading '{path}': {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    missing = [c for c in columns if c not in t.columns]
    if missing:
        fail(f"'{path}': missing column '{missing[0]}'")
    return t


def write(t, path):
    """Writes `t` to `path` through a hidden file beside it, renamed when complete."""
    d, name = os.path.split(path)
    tmp = os.path.join(d, f".{name}.partial.parquet")
    t.write_parquet(tmp)
    os.replace(tmp, path)


def jitter_grasps(args):
    if not (np.isfinite(args.shift) and args.shift >= 0):
        fail(f"--shift must be a finite length >= 0 m, got {args.shift}")
    g = read(args.input, ["object_id", "grasp_id", "pose"])
    rng = np.random.default_rng(args.seed)
    poses = np.array(g["pose"].to_list(), dtype=np.float64).reshape(-1, 4, 4)
    phi = rng.uniform(0.0, 2.0 * np.pi, len(poses))
    # the hand's x and z axes in the object frame: columns 0 and 2 of the row-major rotation
    step = args.shift * (np.cos(phi)[:, None] * poses[:, :3, 0] + np.sin(phi)[:, None] * poses[:, :3, 2])
    poses[:, :3, 3] += step
    g = g.with_columns(pl.Series("pose", poses.reshape(-1, 16).tolist(), dtype=g.schema["pose"]))
    write(g, args.output)


def as_preds(args):
    keys = ["object_id", "grasp_id", "youngs_modulus", "substep"]
    s = read(args.input, keys + ["stress", "displacement", "status"])
    s = s.filter(pl.col("status") == "ok").select(keys + ["stress", "displacement"])
    s = s.with_columns(pl.lit("test").alias("split")).select(keys + ["split", "stress", "displacement"])
    write(s, args.output)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("grasps", help="move every grasp by --shift across its closing axis")
    a.add_argument("input")
    a.add_argument("output")
    a.add_argument("--shift", type=float, required=True, help="metres")
    a.add_argument("--seed", type=int, default=0)
    b = sub.add_parser("as-preds", help="a sims table's ok rows as a preds table")
    b.add_argument("input")
    b.add_argument("output")
    args = p.parse_args()
    {"grasps": jitter_grasps, "as-preds": as_preds}[args.cmd](args)


if __name__ == "__main__":
    main()
