"""Procedural die-cast parts as watertight triangle meshes (manifold3d CSG), in millimetres.

Each family is built at a nominal size of about 100-260 mm from a seeded generator, then scaled uniformly so
its largest bounding-box extent equals `size_mm`. Every through-hole and every bore opening is counted while
building, so `params["expected_genus"]` says how many handles the watertight surface must have; tests compare
it with manifold3d's own genus and with the Euler characteristic of the output mesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import manifold3d as mf
import numpy as np

FAMILIES = ("gearbox_housing", "pump_body", "bracket", "cover", "manifold")
SIZE_RANGE_MM = (80.0, 800.0)

# Facet length (nominal mm) for cylinders: fine enough that bores read as round at 0.1 mm noise.
_FACET_MM = 3.0


@dataclass
class PartMesh:
    """A watertight part: vertices (V, 3) float64 mm, centred on its bounding box; triangles (F, 3) int64."""

    vertices: np.ndarray
    triangles: np.ndarray
    family: str
    params: dict = field(default_factory=dict)

    @property
    def part_id(self) -> str:
        return f"{self.family}-{self.params.get('seed', 0)}"

    @property
    def radius_mm(self) -> float:
        """Radius of the bounding sphere about the origin (the bounding-box centre)."""
        return float(np.linalg.norm(self.vertices, axis=1).max())


# --- CSG helpers (nominal mm). Cylinders are centred on `c` along `axis`. ---


def _segments(r: float) -> int:
    return int(np.clip(round(2 * math.pi * r / _FACET_MM), 24, 96))


def _box(sx: float, sy: float, sz: float, c=(0.0, 0.0, 0.0)) -> mf.Manifold:
    return mf.Manifold.cube([sx, sy, sz], center=True).translate(list(map(float, c)))


def _box_z(sx: float, sy: float, z0: float, z1: float, x: float = 0.0, y: float = 0.0) -> mf.Manifold:
    return _box(sx, sy, z1 - z0, (x, y, (z0 + z1) / 2))


def _cyl(r: float, h: float, c=(0.0, 0.0, 0.0), axis: str = "z") -> mf.Manifold:
    m = mf.Manifold.cylinder(h, r, r, _segments(r), center=True)
    if axis == "x":
        m = m.rotate([0.0, 90.0, 0.0])
    elif axis == "y":
        m = m.rotate([90.0, 0.0, 0.0])
    return m.translate(list(map(float, c)))


def _rounded_plate(sx: float, sy: float, z0: float, z1: float, rc: float) -> mf.Manifold:
    """Rectangle sx x sy with corner radius rc, extruded from z0 to z1."""
    h = z1 - z0
    zc = (z0 + z1) / 2
    corners = [_cyl(rc, h, (sgx * (sx / 2 - rc), sgy * (sy / 2 - rc), zc)) for sgx in (-1, 1) for sgy in (-1, 1)]
    return mf.Manifold.batch_hull(corners)


def _union(parts: list[mf.Manifold]) -> mf.Manifold:
    return mf.Manifold.batch_boolean(parts, mf.OpType.Add)


def _subtract(base: mf.Manifold, cuts: list[mf.Manifold]) -> mf.Manifold:
    if not cuts:
        return base
    return base - _union(cuts)


# --- Families. Each returns (manifold, params) with params["expected_genus"]. ---


def _gearbox_housing(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """Open-top ribbed housing with a bolt flange, bearing bosses bored into the cavity."""
    L, W, H = rng.uniform(160, 240), rng.uniform(100, 150), rng.uniform(80, 120)
    wall, tf, m = rng.uniform(6, 9), rng.uniform(8, 12), rng.uniform(16, 22)
    r_bolt = rng.uniform(0.2, 0.28) * m
    cavity = _box_z(L - 2 * wall, W - 2 * wall, wall, H + 5)
    shell = _box_z(L, W, 0, H)
    flange = _rounded_plate(L + 2 * m, W + 2 * m, H - tf, H, 0.8 * m)
    # Bolt holes on a ring m/2 outside the walls: corners plus evenly spaced intermediates.
    n_long, n_short = int(rng.integers(1, 4)), int(rng.integers(0, 2))
    xo, yo = L / 2 + m / 2, W / 2 + m / 2
    xs = np.linspace(-xo, xo, n_long + 2)
    ys = np.linspace(-yo, yo, n_short + 2)
    holes = {(float(x), float(sy * yo)) for x in xs for sy in (-1, 1)} | {
        (float(sx * xo), float(y)) for y in ys for sx in (-1, 1)
    }
    holes = sorted(holes)
    # Bearing bosses on the long walls, bored through into the cavity.
    n_boss = int(rng.integers(1, 3))
    r_boss = rng.uniform(0.22, 0.3) * (H - tf - wall)
    z_boss = wall + (H - tf - wall) / 2
    boss_x = [0.0] if n_boss == 1 else [-L / 4, L / 4]
    boss_depth = rng.uniform(8, 16)
    bosses, bores = [], []
    for i, bx in enumerate(boss_x):
        side = 1 if i % 2 == 0 else -1
        y_out = side * (W / 2 + boss_depth / 2)
        bosses.append(_cyl(r_boss, boss_depth + 1, (bx, y_out - side * 0.5, z_boss), "y"))
        r_bore = 0.6 * r_boss
        y_mid = side * (W / 2 + boss_depth - (boss_depth + wall + 2) / 2 + 0.5)
        bores.append(_cyl(r_bore, boss_depth + wall + 3, (bx, y_mid, z_boss), "y"))
    # Vertical ribs on the long walls, between bolt holes and clear of the bosses.
    rib_t, rib_d = rng.uniform(4, 6), 0.18 * m
    ribs = []
    for x0, x1 in zip(xs[:-1], xs[1:], strict=True):
        x = float((x0 + x1) / 2)
        if abs(x) > L / 2 - rib_t:
            continue
        for side in (-1, 1):
            if any(abs(x - bx) < r_boss + rib_t + 2 for bx in boss_x):
                continue
            ribs.append(_box_z(rib_t, rib_d + 1, 0, H - tf + 0.5, x, side * (W / 2 + rib_d / 2 - 0.5)))
    body = _union([shell, flange, *bosses, *ribs])
    cuts = [cavity, *bores] + [_cyl(r_bolt, tf + 4, (x, y, H - tf / 2)) for x, y in holes]
    part = _subtract(body, cuts)
    params = {"length": L, "width": W, "height": H, "wall": wall, "bolt_holes": len(holes), "bosses": n_boss}
    params["ribs"] = len(ribs)
    params["expected_genus"] = len(holes) + n_boss
    return part, params


def _pump_body(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """Cylindrical body with a through bore, intersecting side-stub bores, bolted flanges and pads."""
    Rb, Hb = rng.uniform(40, 60), rng.uniform(100, 150)
    r_main = rng.uniform(0.45, 0.55) * Rb
    tf = rng.uniform(10, 14)
    Rf = Rb + rng.uniform(18, 24)
    n_bolt = int(rng.choice([4, 6, 8]))
    r_bolt = rng.uniform(0.18, 0.25) * (Rf - Rb)
    top_flange = bool(rng.random() < 0.5)
    body = [_cyl(Rb, Hb, (0, 0, Hb / 2)), _cyl(Rf, tf, (0, 0, tf / 2))]
    cuts = [_cyl(r_main, Hb + 10, (0, 0, Hb / 2))]
    flange_z = [tf / 2] + ([Hb - tf / 2] if top_flange else [])
    if top_flange:
        body.append(_cyl(Rf, tf, (0, 0, Hb - tf / 2)))
    rot0 = rng.uniform(0, 360)
    for zf in flange_z:
        for k in range(n_bolt):
            a = math.radians(rot0 + 360.0 * k / n_bolt + 180.0 / n_bolt)
            rr = (Rb + Rf) / 2
            cuts.append(_cyl(r_bolt, tf + 4, (rr * math.cos(a), rr * math.sin(a), zf)))
    # Stubs at distinct quarter azimuths; their bores run from the axis out, intersecting the main bore.
    n_stub = int(rng.integers(1, 4))
    azimuths = rng.permutation(4)[:n_stub]
    used = set(int(a) for a in azimuths)
    stubs = 0
    for q in azimuths:
        a = math.radians(rot0 + 90.0 * q)
        rs = rng.uniform(0.3, 0.42) * Rb
        z_top = Hb - (tf if top_flange else 0)
        # A short body cannot hold a wide stub between its flanges: narrow the stub until it fits.
        if 3 * rs > z_top - tf - 8:
            rs = 0.95 * (z_top - tf - 8) / 3
        zc = rng.uniform(tf + 1.5 * rs + 4, z_top - 1.5 * rs - 4)
        Ls = rng.uniform(25, 50)
        reach = Rb + Ls
        d = np.array([math.cos(a), math.sin(a), 0.0])
        rot = [0.0, 90.0, math.degrees(a)]
        tube = mf.Manifold.cylinder(reach, rs, rs, _segments(rs)).rotate(rot).translate([0.0, 0.0, zc])
        lip = mf.Manifold.cylinder(8, 1.45 * rs, 1.45 * rs, _segments(1.45 * rs)).rotate(rot)
        lip = lip.translate(list(map(float, d * (reach - 8) + [0, 0, zc])))
        bore = mf.Manifold.cylinder(reach + 5, 0.62 * rs, 0.62 * rs, _segments(rs)).rotate(rot)
        body += [tube, lip]
        cuts.append(bore.translate([0.0, 0.0, zc]))
        stubs += 1
    # Pads with blind tapped holes on the free azimuths: bosses that add no handle.
    pads = 0
    for q in range(4):
        if q in used or rng.random() < 0.5:
            continue
        a = math.radians(rot0 + 90.0 * q)
        rp = rng.uniform(8, 12)
        zc = rng.uniform(tf + rp + 4, Hb - (tf if top_flange else 0) - rp - 4)
        rot = [0.0, 90.0, math.degrees(a)]
        pad = mf.Manifold.cylinder(Rb + 6, rp, rp, _segments(rp)).rotate(rot).translate([0.0, 0.0, zc])
        hole = mf.Manifold.cylinder(10, 0.4 * rp, 0.4 * rp, _segments(rp)).rotate(rot)
        d = np.array([math.cos(a), math.sin(a), 0.0])
        body.append(pad)
        cuts.append(hole.translate(list(map(float, d * (Rb - 3) + [0, 0, zc]))))
        pads += 1
    part = _subtract(_union(body), cuts)
    n_flange_holes = n_bolt * len(flange_z)
    params = {"body_radius": Rb, "height": Hb, "stubs": stubs, "pads": pads, "bolt_holes": n_flange_holes}
    # Openings of the bore network (2 ends of the main bore + one per stub) minus one, plus the bolt holes.
    params["expected_genus"] = (2 + stubs) - 1 + n_flange_holes
    return part, params


def _bracket(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """L bracket: base plate with mounting holes, upright with gussets, lugs with pin holes on top."""
    A, B, t = rng.uniform(120, 200), rng.uniform(70, 110), rng.uniform(8, 14)
    w = rng.uniform(0.55, 0.9) * A
    Hu = rng.uniform(60, 120)
    rc = rng.uniform(6, 12)
    base = _rounded_plate(A, B, 0, t, rc)
    y_up = -B / 2 + t / 2
    upright = _box_z(w, t, 0, Hu, 0, y_up)
    body = [base, upright]
    cuts = []
    # Mounting holes near the front edge; the gussets stop short of them.
    margin = rng.uniform(14, 20)
    r_hole = rng.uniform(0.25, 0.35) * margin
    n_holes = int(rng.choice([2, 3, 4]))
    hx = np.linspace(-(A / 2 - margin), A / 2 - margin, n_holes)
    hy = B / 2 - margin
    for x in hx:
        cuts.append(_cyl(r_hole, t + 4, (float(x), hy, t / 2)))
    tg = rng.uniform(5, 8)
    gl = min(rng.uniform(0.4, 0.7) * (B - t), hy - r_hole - 4 - (-B / 2 + t))
    gh = rng.uniform(0.5, 0.85) * Hu
    for sx in (-1, 1):
        x = sx * (w / 2 - tg / 2)
        foot = _box_z(tg, gl, 0, t, x, -B / 2 + t + gl / 2)
        spine = _box_z(tg, t, 0, gh, x, y_up)
        body.append(mf.Manifold.batch_hull([foot, spine]))
    # Lugs: rounded tabs above the upright, each with a pin hole along y.
    n_lugs = int(rng.integers(1, 3))
    rl = rng.uniform(0.12, 0.2) * w if n_lugs == 2 else rng.uniform(0.18, 0.3) * w
    lug_x = [0.0] if n_lugs == 1 else [-w / 2 + rl + 2, w / 2 - rl - 2]
    for x in lug_x:
        tab = mf.Manifold.batch_hull([_box_z(2 * rl, t, Hu - 1, Hu, x, y_up), _cyl(rl, t, (x, y_up, Hu + rl), "y")])
        body.append(tab)
        cuts.append(_cyl(rng.uniform(0.4, 0.55) * rl, t + 4, (x, y_up, Hu + rl), "y"))
    # A lightening hole in the upright when it is tall enough to keep clear of base and gussets.
    r_up = rng.uniform(0.1, 0.18) * Hu
    z_up = t + (Hu - t) / 2
    up_hole = bool(z_up - r_up > t + 4 and z_up + r_up < Hu - 4 and r_up < w / 2 - tg - 4)
    if up_hole:
        cuts.append(_cyl(r_up, t + 4, (0.0, y_up, z_up), "y"))
    part = _subtract(_union(body), cuts)
    params = {"length": A, "depth": B, "thickness": t, "upright_height": Hu, "lugs": n_lugs, "holes": n_holes}
    params["upright_hole"] = up_hole
    params["expected_genus"] = n_holes + n_lugs + int(up_hole)
    return part, params


def _cover(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """Cover plate with a recessed underside, top pockets, bored bosses and a bolt-hole rim."""
    A, B, T = rng.uniform(150, 260), rng.uniform(100, 180), rng.uniform(14, 22)
    e = rng.uniform(16, 22)
    plate = _rounded_plate(A, B, 0, T, 0.9 * e)
    cuts = [_box_z(A - 2 * e, B - 2 * e, -1, 0.4 * T)]  # underside recess, open below: no handle
    body = [plate]
    # Bolt holes on the rim band.
    r_bolt = rng.uniform(0.18, 0.25) * e
    nx, ny = int(rng.integers(2, 5)), int(rng.integers(2, 4))
    xo, yo = A / 2 - e / 2, B / 2 - e / 2
    holes = {(float(x), float(sy * yo)) for x in np.linspace(-xo, xo, nx) for sy in (-1, 1)} | {
        (float(sx * xo), float(y)) for y in np.linspace(-yo, yo, ny) for sx in (-1, 1)
    }
    for x, y in sorted(holes):
        cuts.append(_cyl(r_bolt, T + 4, (x, y, T / 2)))
    # Top features on a 3 x 2 grid of cells: pocket, boss or nothing.
    cx, cy = (A - 2 * e) / 3, (B - 2 * e) / 2
    pockets = bosses = 0
    for i in range(3):
        for j in range(2):
            x = -A / 2 + e + cx * (i + 0.5)
            y = -B / 2 + e + cy * (j + 0.5)
            kind = rng.choice(["pocket", "boss", "none"], p=[0.4, 0.4, 0.2])
            if kind == "pocket":
                px, py = cx * rng.uniform(0.5, 0.8), cy * rng.uniform(0.5, 0.8)
                cuts.append(_box_z(px, py, T - rng.uniform(0.2, 0.4) * T, T + 1, x, y))
                pockets += 1
            elif kind == "boss":
                rb = min(cx, cy) * rng.uniform(0.18, 0.3)
                hb = rng.uniform(8, 20)
                body.append(_cyl(rb, hb + 1, (x, y, T + hb / 2 - 0.5)))
                cuts.append(_cyl(0.45 * rb, hb, (x, y, T + hb / 2 + 0.6)))  # blind hole from the boss top
                bosses += 1
    part = _subtract(_union(body), cuts)
    params = {"length": A, "width": B, "thickness": T, "bolt_holes": len(holes), "pockets": pockets}
    params["bosses"] = bosses
    params["expected_genus"] = len(holes)
    return part, params


def _manifold(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """Hydraulic manifold block: a through gallery, ported pipes on top and sides, mounting holes."""
    A, B, C = rng.uniform(140, 240), rng.uniform(60, 90), rng.uniform(60, 90)
    rg = rng.uniform(0.12, 0.17) * min(B, C)
    zg = C / 2
    block = _box_z(A, B, 0, C)
    body = [block]
    cuts = [_cyl(rg, A + 10, (0, 0, zg), "x")]
    end_pipes = int(rng.integers(0, 3))
    for k in range(end_pipes):
        s = -1 if k == 0 else 1
        lp = rng.uniform(20, 40)
        body.append(_cyl(rg + 5, lp + 1, (s * (A / 2 + lp / 2 - 0.5), 0, zg), "x"))
        cuts.append(_cyl(rg, lp + 6, (s * (A / 2 + lp / 2), 0, zg), "x"))
    margin = rng.uniform(12, 16)
    r_mount = rng.uniform(0.3, 0.4) * margin
    # Mounting holes sit between the gallery and the side faces, clear of both.
    y_m = (rg + (B / 2)) / 2
    r_mount = min(r_mount, (B / 2 - rg) / 2 - 3)
    mounts = [(sx * (A / 2 - margin), sy * y_m) for sx in (-1, 1) for sy in (-1, 1)]
    for x, y in mounts:
        cuts.append(_cyl(r_mount, C + 4, (x, y, C / 2)))
    # Port slots along the gallery, each top, side (+y or -y) or empty; each port opens into the gallery.
    n_slots = int(rng.integers(2, 5))
    x_lo, x_hi = -(A / 2 - 2 * margin - 12), A / 2 - 2 * margin - 12
    xs = np.linspace(x_lo, x_hi, n_slots)
    ports = 0
    for x in xs:
        kind = rng.choice(["top", "side", "top"])
        rp = rng.uniform(0.55, 0.8) * rg
        ro = rp + rng.uniform(4, 7)
        if (x_hi - x_lo) / max(n_slots - 1, 1) < 2 * ro + 4 and n_slots > 1:
            continue
        hp = rng.uniform(20, 45)
        if kind == "top":
            body.append(_cyl(ro, hp + 1, (float(x), 0, C + hp / 2 - 0.5)))
            cuts.append(_cyl(rp, C - zg + hp + 2, (float(x), 0, zg + (C - zg + hp + 2) / 2)))
        else:
            s = 1 if rng.random() < 0.5 else -1
            body.append(_cyl(ro, hp + 1, (float(x), s * (B / 2 + hp / 2 - 0.5), zg), "y"))
            cuts.append(_cyl(rp, B / 2 + hp + 2, (float(x), s * (B / 2 + hp + 2) / 2, zg), "y"))
        ports += 1
    part = _subtract(_union(body), cuts)
    params = {"length": A, "width": B, "height": C, "ports": ports, "end_pipes": end_pipes, "mount_holes": 4}
    params["expected_genus"] = (2 + ports) - 1 + len(mounts)
    return part, params


_BUILDERS = {
    "gearbox_housing": _gearbox_housing,
    "pump_body": _pump_body,
    "bracket": _bracket,
    "cover": _cover,
    "manifold": _manifold,
}


def random_size_mm(rng: np.random.Generator, size_range=SIZE_RANGE_MM) -> float:
    """Log-uniform size: as many small parts per octave as large ones."""
    lo, hi = size_range
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def make_part(family: str, seed: int, size_mm: float | None = None) -> PartMesh:
    """Build one part of `family`, deterministic from `seed`; size_mm = largest extent (None: log-uniform 80-800)."""
    if family not in _BUILDERS:
        raise ValueError(f"unknown part family {family!r}; choose one of {FAMILIES}")
    rng = np.random.default_rng([int(seed), FAMILIES.index(family)])
    solid, params = _BUILDERS[family](rng)
    if size_mm is None:
        size_mm = random_size_mm(rng)
    if not (1.0 <= size_mm <= 1e5):
        raise ValueError(f"size_mm must be between 1 and 1e5 mm, got {size_mm}")
    bb = np.asarray(solid.bounding_box(), dtype=np.float64).reshape(2, 3)
    centre, extent = bb.mean(axis=0), bb[1] - bb[0]
    scale = float(size_mm) / float(extent.max())
    solid = solid.translate(list(map(float, -centre))).scale([scale] * 3)
    if solid.status() != mf.Error.NoError:
        raise RuntimeError(f"{family} seed {seed}: CSG failed ({solid.status()})")
    mesh = solid.to_mesh64()
    vertices = np.array(mesh.vert_properties, dtype=np.float64)[:, :3].copy()
    triangles = np.array(mesh.tri_verts, dtype=np.int64)
    params = {k: (float(v) if isinstance(v, float | np.floating) else v) for k, v in params.items()}
    params.update(seed=int(seed), size_mm=float(size_mm), scale=scale, genus=int(solid.genus()))
    params["extent_mm"] = [float(v) for v in extent * scale]
    return PartMesh(vertices=vertices, triangles=triangles, family=family, params=params)
