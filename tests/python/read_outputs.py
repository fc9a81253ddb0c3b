"""Reads every table and mesh a demo run wrote with the tools users open them in: Polars, pyarrow
and DuckDB for the Parquet tables, meshio for the VTU files (what ParaView reads).

    python tests/python/read_outputs.py DEMO_DIR --objects N --grasps G --substeps S --moduli M

Checks that the readers agree with each other (rows, columns), that the tables agree with the
run's configuration and with each other (vertex counts, substeps, grasps per object), that the
report's Table I shows the pooled τ that metrics.parquet holds, and that each VTU's fields are the
simulated ones. Prints one line per file read; exits 1 with the reason on the first mismatch.
"""

import argparse
import math
import re
import sys
from pathlib import Path

import duckdb
import meshio
import numpy as np
import polars as pl
import pyarrow.parquet as pq

STATUSES = {
    "ok",
    "slip",
    "lost_contact",
    "extreme_compression",
    "inverted",
    "solver_failure",
    "no_contact",
}


def fail(msg):
    print(f"read_outputs: {msg}", file=sys.stderr)
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)


def read_everywhere(path):
    """The table through Polars, with pyarrow's and DuckDB's row counts and pyarrow's columns."""
    df = pl.read_parquet(path)
    pa_table = pq.read_table(path)
    check(
        pa_table.num_rows == df.height,
        f"{path}: pyarrow reads {pa_table.num_rows} rows, polars {df.height}",
    )
    check(
        pa_table.column_names == df.columns,
        f"{path}: pyarrow columns {pa_table.column_names} != polars {df.columns}",
    )
    n_duck = duckdb.sql(f"SELECT count(*) FROM read_parquet('{path}')").fetchall()[0][0]
    check(n_duck == df.height, f"{path}: duckdb counts {n_duck} rows, polars {df.height}")
    check(df.height > 0, f"{path}: no rows")
    print(f"{path}: {df.height} rows, {len(df.columns)} columns (polars = pyarrow = duckdb)")
    return df


def check_objects(path, objects, expected):
    check(objects.height == expected, f"{path}: {objects.height} objects, expected {expected}")
    nv = objects["vertices"].list.len()
    check(
        (objects["is_surface"].list.len() == nv).all(),
        f"{path}: is_surface and vertices differ in length",
    )
    top = objects.select(pl.col("tets").list.eval(pl.element().arr.max()).list.max())
    check(
        (top.to_series() < nv).all(),
        f"{path}: a tetrahedron names a vertex past the end",
    )
    return dict(zip(objects["object_id"], nv))


def check_sims(path, sims, n_vertices, substeps, moduli, grasps):
    statuses = set(sims["status"].unique())
    check(statuses <= STATUSES, f"{path}: unknown status {statuses - STATUSES}")
    check(
        sims["substep"].min() >= 1 and sims["substep"].max() == substeps,
        f"{path}: substeps run {sims['substep'].min()}..{sims['substep'].max()}, expected 1..{substeps}",
    )
    if moduli is not None:
        check(
            sims["youngs_modulus"].n_unique() == moduli,
            f"{path}: {sims['youngs_modulus'].n_unique()} moduli, expected {moduli}",
        )
    per = sims.group_by("object_id", "grasp_id", "youngs_modulus").len()
    check(
        (per["len"] <= substeps).all(),
        f"{path}: a ramp has more than {substeps} substeps",
    )
    if grasps is not None:
        ramps = per.group_by("object_id").len()
        check(
            (ramps["len"] == grasps * moduli).all(),
            f"{path}: ramps per object {ramps['len'].to_list()}, expected {grasps} grasps × {moduli} moduli",
        )
    lens = sims.select(
        "object_id",
        pl.col("stress").list.len().alias("ns"),
        pl.col("displacement").list.len().alias("nd"),
    )
    for oid, ns, nd in lens.unique().iter_rows():
        check(oid in n_vertices, f"{path}: object {oid} is not in the objects table")
        check(
            ns == nd == n_vertices[oid],
            f"{path}: {oid} has {ns} stresses and {nd} displacements for {n_vertices[oid]} vertices",
        )
    ok = sims.filter(pl.col("status") == "ok")
    check(ok.height > 0, f"{path}: no ok substep")
    s = ok["stress"].explode()
    check(s.is_finite().all() and s.min() >= 0, f"{path}: an ok substep has a negative or non-finite stress")


def check_report(demo, metrics):
    """The report's Table I shows the pooled τ that metrics.parquet holds (to two decimals)."""
    report = (demo / "REPORT.md").read_text()
    cells = lambda line: [c.strip() for c in line.strip().strip("|").split("|")]
    header = cells(next(l for l in report.splitlines() if l.startswith("| generalisation level")))
    row = cells(
        next(
            l
            for l in report.splitlines()
            if l.startswith("| unseen grasps") and "`split_grasp`" in l
        )
    )
    for col, metric in [
        ("τ_s pooled", "kendall_tau_stress_pooled"),
        ("τ_d pooled", "kendall_tau_deformation_pooled"),
    ]:
        v = metrics.filter(
            (pl.col("split") == "split_grasp")
            & (pl.col("group") == "all")
            & (pl.col("metric") == metric)
        )["value"]
        check(v.len() == 1, f"metrics.parquet: {v.len()} rows for {metric}")
        shown = row[header.index(col)]
        check(
            shown == f"{v[0]:.2f}",
            f"REPORT.md shows {col} = {shown}, metrics.parquet holds {v[0]:.4f}",
        )
        print(f"REPORT.md: {col} {shown} = metrics.parquet {metric} {v[0]:.4f}")


def check_vtu(path, sims, n_vertices):
    m = re.fullmatch(r"(.+)-g(\d+)-E([0-9.e+-]+)-s(\d+)", path.stem)
    check(m is not None, f"{path}: name is not <object>-g<grasp>-E<modulus>-s<substep>")
    oid, gid, youngs, sub = m[1], int(m[2]), float(m[3]), int(m[4])
    mesh = meshio.read(path)
    check(
        len(mesh.points) == n_vertices[oid],
        f"{path}: {len(mesh.points)} points, {oid} has {n_vertices[oid]} vertices",
    )
    check(
        [c.type for c in mesh.cells] == ["tetra"],
        f"{path}: cells {[c.type for c in mesh.cells]}, expected tetra",
    )
    row = sims.filter(
        (pl.col("object_id") == oid)
        & (pl.col("grasp_id") == gid)
        & ((pl.col("youngs_modulus") / youngs - 1).abs() < 1e-9)
        & (pl.col("substep") == sub)
    )
    check(row.height == 1, f"{path}: {row.height} sims rows for ({oid}, {gid}, {youngs}, {sub})")
    stress = np.asarray(row["stress"][0].to_list(), dtype=np.float64)
    disp = np.asarray(row["displacement"][0].to_list(), dtype=np.float64)
    got_s = mesh.point_data["stress_true"]
    got_d = mesh.point_data["displacement_true"]
    check(
        np.allclose(got_s, stress, rtol=1e-6, atol=0),
        f"{path}: stress_true differs from sims.parquet by up to {np.abs(got_s - stress).max():.3g} Pa",
    )
    check(
        np.allclose(got_d, disp, rtol=1e-6, atol=1e-12),
        f"{path}: displacement_true differs from sims.parquet",
    )
    print(
        f"{path}: {len(mesh.points)} points, {len(mesh.cells[0].data)} tetrahedra, "
        f"fields {sorted(mesh.point_data)}; stress_true = sims.parquet (max {stress.max():.4g} Pa)"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path)
    ap.add_argument("--objects", type=int, required=True)
    ap.add_argument("--grasps", type=int, required=True)
    ap.add_argument("--substeps", type=int, required=True)
    ap.add_argument("--moduli", type=int, required=True)
    a = ap.parse_args()
    demo = a.demo
    tables = sorted(demo.rglob("*.parquet"))
    check(tables, f"{demo}: no Parquet tables")
    read = {p.relative_to(demo).as_posix(): read_everywhere(p) for p in tables}
    for need in ["objects.parquet", "grasps.parquet", "sims.parquet", "metrics.parquet"]:
        check(need in read, f"{demo}: no {need}")

    n_vertices = check_objects(demo / "objects.parquet", read["objects.parquet"], a.objects)
    grasps = read["grasps.parquet"]
    per_object = grasps.group_by("object_id").len()
    check(
        set(per_object["object_id"]) == set(n_vertices) and (per_object["len"] == a.grasps).all(),
        f"grasps.parquet: grasps per object {dict(per_object.iter_rows())}, expected {a.grasps} each",
    )
    sims = read["sims.parquet"]
    check_sims(demo / "sims.parquet", sims, n_vertices, a.substeps, a.moduli, a.grasps)
    if "heldout/objects.parquet" in read:
        held = read["heldout/objects.parquet"]
        n_held = dict(zip(held["object_id"], held["vertices"].list.len()))
        all_vertices = {**n_vertices, **n_held}
        for name in ["heldout/sims.parquet", "refine/sims.parquet"]:
            if name in read:
                check_sims(demo / name, read[name], all_vertices, a.substeps, None, None)
    else:
        all_vertices = n_vertices
    if "preds.parquet" in read:
        preds = read["preds.parquet"]
        for oid, n in preds.select("object_id", pl.col("stress").list.len()).unique().iter_rows():
            check(n == all_vertices[oid], f"preds.parquet: {oid} has {n} stresses for {all_vertices[oid]} vertices")
    metrics = read["metrics.parquet"]
    taus = metrics.filter(pl.col("metric").str.starts_with("kendall_tau"))["value"]
    check(
        taus.len() > 0 and all(-1 <= t <= 1 for t in taus if not math.isnan(t)),
        "metrics.parquet: a Kendall τ outside [-1, 1]",
    )
    check_report(demo, metrics)

    vtus = sorted(demo.rglob("*.vtu"))
    check(vtus, f"{demo}: no VTU files")
    for v in vtus:
        check_vtu(v, sims, n_vertices)
    print(f"read_outputs: {len(tables)} tables and {len(vtus)} VTU files read")


if __name__ == "__main__":
    main()
