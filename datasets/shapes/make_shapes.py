"""Builds the shipped fruit- and container-like test shapes as closed triangle meshes (OBJ, metres).

Each shape is a surface of revolution (or a swept rounded-rectangle section) with an analytic
profile, triangulated on a (ring × segment) grid with one pole vertex at each end, faces wound
counter-clockwise seen from outside. They stand in for the paper's scanned mustard bottle, lemon
and strawberry: shapes outside the primitive training categories, for the unseen-object split.

Run:  python3 datasets/shapes/make_shapes.py   (stdlib only; rewrites the .obj files beside it)
"""
import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))


def revolve(profile, rings=48, segments=64, section=None):
    """profile(t) -> (rho, z) for t in [0, 1] from the bottom pole (rho = 0) to the top pole.
    section(phi) -> radial scale of the cross-section at angle phi (1 = circle)."""
    verts, faces = [], []
    rho0, z0 = profile(0.0)
    verts.append((0.0, 0.0, z0))
    for i in range(1, rings):
        rho, z = profile(i / rings)
        for j in range(segments):
            phi = 2 * math.pi * j / segments
            s = section(phi, i / rings) if section else 1.0
            verts.append((rho * s * math.cos(phi), rho * s * math.sin(phi), z))
    rho1, z1 = profile(1.0)
    verts.append((0.0, 0.0, z1))
    top = len(verts) - 1
    ring = lambda i, j: 1 + (i - 1) * segments + (j % segments)
    for j in range(segments):  # bottom cap: looking from below (−z), counter-clockwise
        faces.append((0, ring(1, j + 1), ring(1, j)))
    for i in range(1, rings - 1):
        for j in range(segments):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j + 1), ring(i + 1, j)
            faces.append((a, b, c))
            faces.append((a, c, d))
    for j in range(segments):
        faces.append((top, ring(rings - 1, j), ring(rings - 1, j + 1)))
    return verts, faces


def lemon(t):
    # prolate body 7 cm long, 5.2 cm wide, with a small nipple at each tip
    th = math.pi * t
    a, b = 0.033, 0.026
    z = -a * math.cos(th)
    tip = 0.0025 * math.exp(-((math.sin(th) / 0.18) ** 2))
    z += -tip if t < 0.5 else tip
    return b * math.sin(th) ** 0.9, z


def strawberry(t):
    # rounded cone, 4.4 cm tall and 3.6 cm wide at the shoulder, flat-ish calyx end on top
    th = math.pi * t
    z = -0.022 * math.cos(th)
    u = (z + 0.022) / 0.044  # 0 at the tip, 1 at the top
    rho = 0.018 * math.sin(th) ** 0.8 * (0.35 + 0.65 * math.sqrt(max(u, 0.0))) / 0.9
    return min(rho, 0.018), z


def strawberry_section(phi, t):
    # shallow seed bumps: 10 ridges around the axis, fading towards the poles
    return 1.0 + 0.03 * math.sin(10 * phi) * math.sin(math.pi * t)


def pear(t):
    # two bulbs: 4 cm lower body, 2.6 cm neck, 9 cm tall
    th = math.pi * t
    z = -0.045 * math.cos(th)
    u = (z + 0.045) / 0.09
    rho = math.sin(th) * (0.021 * math.exp(-((u - 0.32) / 0.33) ** 2) + 0.012 * math.exp(-((u - 0.75) / 0.25) ** 2) + 0.002)
    return rho, z


def mustard(t):
    # bottle 16 cm tall: rounded body (9 × 5.6 cm section, see mustard_section), then a shoulder,
    # a 2.4 cm neck and a rounded cap, closed at both ends
    z = -0.08 + 0.16 * t
    u = t
    if u < 0.03:  # rounded bottom edge
        rho = 0.045 * math.sqrt(u / 0.03)
    elif u < 0.70:
        rho = 0.045
    elif u < 0.85:  # shoulder
        s = (u - 0.70) / 0.15
        rho = 0.045 - 0.033 * (0.5 - 0.5 * math.cos(math.pi * s))
    elif u < 0.985:
        rho = 0.012
    else:
        rho = 0.012 * math.sqrt(max(0.0, (1.0 - u) / 0.015))
    return rho, z


def mustard_section(phi, t):
    # flattened body section: a superellipse of exponent 4 with axes 1 : 0.62, blending over the
    # shoulder into the round neck
    a, b, n = 1.0, 0.62, 4.0
    c, s = abs(math.cos(phi)), abs(math.sin(phi))
    r = ((c / a) ** n + (s / b) ** n) ** (-1.0 / n)
    w = 0.0 if t < 0.70 else min(1.0, (t - 0.70) / 0.15)
    return (1.0 - w) * r + w * 1.0


def jar(t):
    # wide container: 8 cm tall, 7 cm diameter, rounded edges
    z = -0.04 + 0.08 * t
    r, e = 0.035, 0.006
    if t < 0.1:
        q = t / 0.1
        rho = (r - e) + e * math.sin(0.5 * math.pi * q) if q > 0 else 0.0
        rho = rho * min(1.0, q * 6)
    elif t > 0.9:
        q = (1.0 - t) / 0.1
        rho = ((r - e) + e * math.sin(0.5 * math.pi * q)) * min(1.0, q * 6)
    else:
        rho = r
    return rho, z


def write_obj(name, verts, faces):
    path = os.path.join(HERE, name + ".obj")
    with open(path, "w") as f:
        f.write(f"# {name}: made by make_shapes.py (surface of revolution), metres\n")
        for v in verts:
            f.write("v %.7f %.7f %.7f\n" % v)
        for a, b, c in faces:
            f.write(f"f {a + 1} {b + 1} {c + 1}\n")
    return path


def signed_volume(verts, faces):
    vol = 0.0
    for a, b, c in faces:
        ax, ay, az = verts[a]
        bx, by, bz = verts[b]
        cx, cy, cz = verts[c]
        vol += (ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)) / 6.0
    return vol


if __name__ == "__main__":
    shapes = {
        "lemon": (lemon, None),
        "strawberry": (strawberry, strawberry_section),
        "pear": (pear, None),
        "mustard": (mustard, mustard_section),
        "jar": (jar, None),
    }
    for name, (prof, sec) in shapes.items():
        v, f = revolve(prof, section=sec)
        vol = signed_volume(v, f)
        assert vol > 0, f"{name}: faces wound inwards"
        write_obj(name, v, f)
        print(f"{name}: {len(v)} vertices, {len(f)} triangles, volume {vol * 1e6:.1f} cm^3")
