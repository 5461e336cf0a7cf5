"""Procedural shapes for the 13 ShapeNet categories: seeded parametric families built from trimesh primitives.

Each family varies structure, not just size (chairs with legs / a pedestal / sled runners, solid / slatted /
ladder backs, with or without arms; L-shaped and straight sofas; round and rectangular tables; rifles with or
without scopes; ...), so thin parts and long-range structure are present, as in ShapeNet. Parts are closed
primitives that may overlap (the winding-number inside test handles unions) and carry per-part face colours.
Frame: Y up, the object's front towards +z where it has one; sizes in metres before normalisation.
``generate_shape(category, index, seed)`` is a pure function of its arguments.
"""

from __future__ import annotations

import colorsys
from collections.abc import Callable, Sequence

import numpy as np
import trimesh

_SECTIONS = 20  # facets around cylinders and solids of revolution


class _Parts:
    """Collects coloured primitives; `mesh()` concatenates them (overlaps kept: a union by winding number)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.meshes: list[trimesh.Trimesh] = []
        hue = rng.random()
        # a per-shape palette: main, accent, dark and light tones
        self.colors = {
            "main": colorsys.hsv_to_rgb(hue, rng.uniform(0.25, 0.7), rng.uniform(0.45, 0.8)),
            "accent": colorsys.hsv_to_rgb(
                (hue + rng.uniform(0.3, 0.7)) % 1.0, rng.uniform(0.3, 0.7), rng.uniform(0.4, 0.75)
            ),
            "dark": colorsys.hsv_to_rgb(hue, 0.15, rng.uniform(0.15, 0.3)),
            "light": colorsys.hsv_to_rgb(hue, 0.1, rng.uniform(0.7, 0.85)),
            "metal": (0.6, 0.62, 0.65),
        }

    def add(
        self,
        mesh: trimesh.Trimesh,
        color: str | Sequence[float] = "main",
        transform: np.ndarray | None = None,
    ) -> None:
        if transform is not None:
            mesh.apply_transform(transform)
        rgb = np.asarray(self.colors[color] if isinstance(color, str) else color, dtype=np.float64)
        mesh.visual.face_colors = np.append(np.round(rgb * 255), 255).astype(np.uint8)
        self.meshes.append(mesh)

    def box(
        self,
        size: Sequence[float],
        center: Sequence[float],
        color: str = "main",
        rotation: np.ndarray | None = None,
    ) -> None:
        """Axis-aligned box of `size` (x, y, z) at `center`, optionally rotated (3x3) about its centre."""
        transform = np.eye(4)
        if rotation is not None:
            transform[:3, :3] = rotation
        transform[:3, 3] = center
        self.add(trimesh.creation.box(extents=size), color, transform)

    def cylinder(
        self,
        radius: float,
        p0: Sequence[float],
        p1: Sequence[float],
        color: str = "main",
        sections: int = _SECTIONS,
    ) -> None:
        """Cylinder of `radius` from point p0 to point p1."""
        self.add(
            trimesh.creation.cylinder(
                radius=radius, segment=np.array([p0, p1], dtype=np.float64), sections=sections
            ),
            color,
        )

    def revolve(
        self,
        profile: Sequence[Sequence[float]],
        p0: Sequence[float],
        p1: Sequence[float],
        color: str = "main",
    ) -> None:
        """Solid of revolution: `profile` is [(radius, t)] with t in [0, 1] from p0 to p1 (ends on the axis)."""
        p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
        length = float(np.linalg.norm(p1 - p0))
        line = np.array([[r, t * length] for r, t in profile])
        mesh = trimesh.creation.revolve(line, sections=_SECTIONS)
        transform = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], (p1 - p0) / length)
        transform[:3, 3] = p0
        self.add(mesh, color, transform)

    def frustum(
        self, r0: float, r1: float, p0: Sequence[float], p1: Sequence[float], color: str = "main"
    ) -> None:
        """Truncated cone with radius r0 at p0 and r1 at p1."""
        self.revolve([(0.0, 0.0), (r0, 0.0), (r1, 1.0), (0.0, 1.0)], p0, p1, color)

    def sphere(self, radius: float, center: Sequence[float], color: str = "main") -> None:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        mesh.apply_translation(center)
        self.add(mesh, color)

    def hull(self, points: np.ndarray, color: str = "main") -> None:
        """Convex hull of (N, 3) points (wedges, tapered hulls, wings)."""
        self.add(trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64)), color)

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.util.concatenate(self.meshes)


def _rot_x(angle: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle, [1.0, 0.0, 0.0])[:3, :3]


def _rot_z(angle: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle, [0.0, 0.0, 1.0])[:3, :3]


def _slab(
    p: _Parts, size: Sequence[float], center: Sequence[float], radius: float, color: str = "main"
) -> None:
    """Box with rounded vertical edges (x-z corners), as the hull of four vertical cylinders."""
    w, h, d = size
    r = min(radius, w / 2 * 0.99, d / 2 * 0.99)
    corners = []
    for sx in (-1, 1):
        for sz in (-1, 1):
            c = trimesh.creation.cylinder(radius=r, height=h, sections=12)
            c.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            c.apply_translation([sx * (w / 2 - r), 0, sz * (d / 2 - r)])
            corners.append(c.vertices)
    p.hull(np.concatenate(corners) + np.asarray(center), color)


def _legs(
    p: _Parts,
    xs: Sequence[float],
    zs: Sequence[float],
    top: float,
    radius: float,
    square: bool,
    splay: float,
    color: str,
) -> None:
    """A leg under each (x, z) corner from y=top to the floor, splayed outwards by `splay` at the floor."""
    for x in xs:
        for z in zs:
            foot = [x + np.sign(x) * splay, 0.0, z + np.sign(z) * splay]
            if square and splay == 0:
                p.box([2 * radius, top, 2 * radius], [x, top / 2, z], color)
            else:
                p.cylinder(radius, foot, [x, top, z], color)


# --------------------------------------------------------------------------------------------------- families
def _chair(p: _Parts) -> None:
    rng = p.rng
    w, d = rng.uniform(0.4, 0.55), rng.uniform(0.4, 0.52)
    h, th = rng.uniform(0.4, 0.5), rng.uniform(0.03, 0.08)
    base = rng.choice(["legs", "legs", "pedestal", "sled"])
    round_seat = base == "pedestal" and rng.random() < 0.4
    if round_seat:
        p.cylinder(w / 2, [0, h - th, 0], [0, h, 0])
    else:
        p.box([w, th, d], [0, h - th / 2, 0])
    frame = "accent" if rng.random() < 0.5 else "main"
    if base == "legs":
        _chair_legs(p, w, d, h - th, frame)
    elif base == "pedestal":
        _chair_pedestal(p, h - th)
    else:
        _chair_sled(p, w, d, h - th)
    _chair_back(p, w, d, h, frame)
    if rng.random() < 0.35:  # arms
        ah, aw = rng.uniform(0.18, 0.26), rng.uniform(0.03, 0.07)
        for x in (-w / 2 + aw / 2, w / 2 - aw / 2):
            p.box([aw, 0.03, d * 0.85], [x, h + ah, -d * 0.05])
            p.box([0.03, ah, 0.03], [x, h + ah / 2, d * 0.3], frame)


def _chair_legs(p: _Parts, w: float, d: float, top: float, frame: str) -> None:
    """Four legs under a w x d seat whose underside is at y=top, sometimes with stretchers between them."""
    rng = p.rng
    r = rng.uniform(0.014, 0.03)
    inset = rng.uniform(0.0, 0.04) + r
    xs, zs = [-w / 2 + inset, w / 2 - inset], [-d / 2 + inset, d / 2 - inset]
    _legs(p, xs, zs, top, r, rng.random() < 0.5, rng.choice([0.0, rng.uniform(0.01, 0.05)]), frame)
    if rng.random() < 0.4:  # stretchers between the legs
        y = rng.uniform(0.1, 0.2)
        for x in xs:
            p.cylinder(r * 0.6, [x, y, zs[0]], [x, y, zs[1]], frame)
        p.cylinder(r * 0.6, [xs[0], y, 0], [xs[1], y, 0], frame)


def _chair_pedestal(p: _Parts, top: float) -> None:
    """A central column up to y=top on 4-5 spokes, some with castors."""
    rng = p.rng
    r = rng.uniform(0.02, 0.04)
    p.cylinder(r, [0, 0.07, 0], [0, top, 0], "metal")
    n_spokes, spoke = int(rng.choice([4, 5])), rng.uniform(0.24, 0.32)
    for k in range(n_spokes):
        a = 2 * np.pi * k / n_spokes
        end = [spoke * np.sin(a), 0.05, spoke * np.cos(a)]
        p.cylinder(0.018, [0, 0.07, 0], end, "dark")
        if rng.random() < 0.7:
            p.sphere(0.025, [end[0], 0.025, end[2]], "dark")


def _chair_sled(p: _Parts, w: float, d: float, top: float) -> None:
    """Two floor runners with uprights up to y=top."""
    r = p.rng.uniform(0.01, 0.018)
    for x in (-w / 2 + 0.03, w / 2 - 0.03):
        p.cylinder(r, [x, r, -d / 2], [x, r, d / 2], "metal")
        for z in (-d / 2 + 0.04, d / 2 - 0.04):
            p.cylinder(r, [x, r, z], [x, top, z], "metal")


def _chair_back(p: _Parts, w: float, d: float, h: float, frame: str) -> None:
    """A solid, slatted or ladder back on the rear edge of the seat (top at y=h), leaning back by a random tilt."""
    rng = p.rng
    back = _Parts(rng)
    back.colors = p.colors
    bh, bt = rng.uniform(0.3, 0.55), rng.uniform(0.02, 0.05)
    style = rng.choice(["solid", "slats", "ladder"])
    if style == "solid":
        back.box([w, bh, bt], [0, bh / 2, 0])
    else:
        post = rng.uniform(0.015, 0.03)
        for x in (-w / 2 + post, w / 2 - post):
            back.box([2 * post, bh, bt], [x, bh / 2, 0], frame)
        back.box([w, rng.uniform(0.04, 0.09), bt], [0, bh - 0.03, 0])
        if style == "slats":
            n = int(rng.integers(2, 7))
            for x in np.linspace(-w / 2 + 3 * post, w / 2 - 3 * post, n):
                back.box([rng.uniform(0.015, 0.04), bh - 0.05, bt * 0.7], [x, (bh - 0.05) / 2, 0])
        else:
            for y in np.linspace(0.08, bh - 0.12, int(rng.integers(1, 4))):
                back.box([w, 0.03, bt * 0.7], [0, y, 0])
    tilt = rng.uniform(0.0, 0.3)
    transform = np.eye(4)
    transform[:3, :3] = _rot_x(-tilt)
    transform[:3, 3] = [0, h, -d / 2 + bt / 2]
    for m in back.meshes:
        p.meshes.append(m.apply_transform(transform))


def _table(p: _Parts) -> None:
    rng = p.rng
    kind = rng.choice(["rect", "rect", "round", "square"])
    h, th = rng.choice([rng.uniform(0.4, 0.5), rng.uniform(0.68, 0.78)]), rng.uniform(0.02, 0.06)
    if kind == "round":
        r = rng.uniform(0.35, 0.65)
        p.cylinder(r, [0, h - th, 0], [0, h, 0])
        half_x = half_z = r / np.sqrt(2)
    else:
        w = rng.uniform(0.9, 1.8) if kind == "rect" else rng.uniform(0.6, 1.0)
        d = rng.uniform(0.5, 0.95) * (1 if kind == "rect" else w / 0.6 * 0.6)
        d = min(d, w)
        p.box([w, th, d], [0, h - th / 2, 0])
        half_x, half_z = w / 2, d / 2
    support = rng.choice(
        ["legs", "legs", "pedestal", "trestle"] if kind != "round" else ["legs", "pedestal", "tripod"]
    )
    r = rng.uniform(0.015, 0.04)
    inset = rng.uniform(0.03, 0.1)
    frame = "accent" if rng.random() < 0.5 else "main"
    if support == "legs":
        xs, zs = [-half_x + inset, half_x - inset], [-half_z + inset, half_z - inset]
        _legs(
            p, xs, zs, h - th, r, rng.random() < 0.6, rng.choice([0.0, 0.0, rng.uniform(0.01, 0.05)]), frame
        )
        if rng.random() < 0.5:  # apron
            ah = rng.uniform(0.05, 0.1)
            p.box([2 * (half_x - inset), ah, 0.02], [0, h - th - ah / 2, half_z - inset], frame)
            p.box([2 * (half_x - inset), ah, 0.02], [0, h - th - ah / 2, -half_z + inset], frame)
        if rng.random() < 0.3:  # lower shelf
            p.box([2 * (half_x - inset), 0.02, 2 * (half_z - inset)], [0, rng.uniform(0.1, 0.25), 0], frame)
    elif support == "tripod":
        for k in range(3):
            a = 2 * np.pi * k / 3
            p.cylinder(
                r,
                [0.8 * half_x * np.sin(a), 0, 0.8 * half_x * np.cos(a)],
                [0.3 * half_x * np.sin(a), h - th, 0.3 * half_x * np.cos(a)],
                frame,
            )
    elif support == "pedestal":
        p.cylinder(rng.uniform(0.04, 0.09), [0, 0, 0], [0, h - th, 0], frame)
        if rng.random() < 0.5:
            p.cylinder(rng.uniform(0.2, 0.35), [0, 0, 0], [0, 0.03, 0], frame)
        else:
            foot = rng.uniform(0.25, 0.4)
            p.box([2 * foot, 0.04, 0.06], [0, 0.02, 0], frame)
            p.box([0.06, 0.04, 2 * foot], [0, 0.02, 0], frame)
    else:  # trestle: two side panels joined by a stretcher
        pw = rng.uniform(0.03, 0.07)
        for x in (-half_x + inset, half_x - inset):
            p.box([pw, h - th, 2 * half_z * 0.8], [x, (h - th) / 2, 0], frame)
        p.box([2 * (half_x - inset), 0.06, 0.04], [0, rng.uniform(0.15, 0.4), 0], frame)


def _sofa(p: _Parts) -> None:
    rng = p.rng
    w, d = rng.uniform(1.5, 2.5), rng.uniform(0.8, 1.0)
    sh = rng.uniform(0.38, 0.46)
    on_legs = rng.random() < 0.5
    y0 = rng.uniform(0.08, 0.15) if on_legs else 0.0
    p.box([w, sh - y0 - 0.12, d], [0, y0 + (sh - y0 - 0.12) / 2, 0])
    if on_legs:
        _legs(
            p,
            [-w / 2 + 0.06, w / 2 - 0.06],
            [-d / 2 + 0.06, d / 2 - 0.06],
            y0,
            0.02,
            rng.random() < 0.5,
            0.0,
            "dark",
        )
    shape = rng.choice(["straight", "straight", "L"])
    n_arms = int(rng.choice([0, 1, 2, 2, 2]))
    bt, bh = rng.uniform(0.15, 0.25), rng.uniform(0.35, 0.5)
    p.box([w, sh + bh - y0, bt], [0, y0 + (sh + bh - y0) / 2, -d / 2 + bt / 2])
    at, ah = rng.uniform(0.1, 0.25), rng.uniform(0.12, 0.25)
    arm_sides = [-1, 1][:n_arms] if n_arms < 2 else [-1, 1]
    if shape == "L":  # chaise extension on one side
        side = rng.choice([-1, 1])
        ext, cw = rng.uniform(0.5, 0.8), rng.uniform(0.6, 0.9)
        cx = side * (w / 2 - cw / 2)
        p.box([cw, sh - y0 - 0.12, ext], [cx, y0 + (sh - y0 - 0.12) / 2, d / 2 + ext / 2])
        p.box([cw - 0.04, 0.12, ext], [cx, sh - 0.06, d / 2 + ext / 2], "accent")
        arm_sides = [s for s in arm_sides if s != side] + ([side] if rng.random() < 0.5 else [])
    for s in arm_sides:
        x = s * (w / 2 - at / 2)
        p.box([at, sh + ah - y0, d], [x, y0 + (sh + ah - y0) / 2, 0])
        if rng.random() < 0.4:
            p.cylinder(at / 2, [x, sh + ah, -d / 2], [x, sh + ah, d / 2])
    # seat cushions between the arms
    inner = w - at * sum(1 for s in arm_sides if abs(s) == 1)
    n = int(rng.integers(1, 4))
    cw = inner / n
    x_start = -w / 2 + (at if -1 in arm_sides else 0)
    for k in range(n):
        p.box([cw - 0.02, 0.12, d - bt - 0.02], [x_start + cw * (k + 0.5), sh - 0.06, bt / 2], "accent")
    if rng.random() < 0.5:  # back cushions
        for k in range(n):
            p.box(
                [cw - 0.03, bh * 0.8, 0.12],
                [x_start + cw * (k + 0.5), sh + bh * 0.4, -d / 2 + bt + 0.05],
                "accent",
            )


def _lamp(p: _Parts) -> None:
    rng = p.rng
    kind = rng.choice(["floor", "desk", "table", "hanging", "tripod"])
    pole = rng.uniform(0.006, 0.015)
    shade_r0, shade_r1 = rng.uniform(0.08, 0.25), rng.uniform(0.05, 0.15)
    if kind == "floor":
        hgt = rng.uniform(1.2, 1.8)
        p.cylinder(rng.uniform(0.12, 0.2), [0, 0, 0], [0, 0.03, 0], "dark")
        top = [0, hgt, 0]
        if rng.random() < 0.4:  # arched floor lamp: a bent pole reaching sideways
            reach = rng.uniform(0.3, 0.7)
            pts = [[0, 0.03, 0], [0, hgt * 0.7, 0], [reach * 0.6, hgt, 0], [reach, hgt * 0.92, 0]]
            for a, b in zip(pts[:-1], pts[1:], strict=False):
                p.cylinder(pole, a, b, "metal")
            top = pts[-1]
            p.frustum(shade_r1, shade_r0 * 0.8, top, [top[0], top[1] - 0.2, 0], "light")
        else:
            p.cylinder(pole, [0, 0.03, 0], top, "metal")
            p.frustum(shade_r0, shade_r1, [0, hgt - 0.15, 0], [0, hgt + 0.1, 0], "light")
    elif kind == "desk":  # articulated: base, two arm segments, joints, cone shade
        p.cylinder(rng.uniform(0.07, 0.12), [0, 0, 0], [0, 0.03, 0], "dark")
        a1, a2 = rng.uniform(0.25, 0.45), rng.uniform(0.25, 0.45)
        t1, t2 = rng.uniform(0.1, 0.6), rng.uniform(0.6, 1.6)
        j1 = np.array([0, 0.03 + a1 * np.cos(t1), a1 * np.sin(t1)])
        j2 = j1 + [0, a2 * np.cos(t2), a2 * np.sin(t2)]
        p.cylinder(pole, [0, 0.03, 0], j1, "metal")
        p.cylinder(pole, j1, j2, "metal")
        p.sphere(pole * 2.5, j1, "dark")
        p.frustum(0.02, rng.uniform(0.06, 0.12), j2, j2 + [0, -0.15, 0.06], "main")
    elif kind == "table":
        body = rng.uniform(0.2, 0.4)
        profile = [
            (0.0, 0.0),
            (rng.uniform(0.06, 0.12), 0.0),
            (rng.uniform(0.05, 0.15), 0.5),
            (rng.uniform(0.02, 0.05), 1.0),
            (0.0, 1.0),
        ]
        p.revolve(profile, [0, 0, 0], [0, body, 0], "main")
        p.cylinder(pole, [0, body, 0], [0, body + 0.15, 0], "metal")
        p.frustum(shade_r0, shade_r1, [0, body + 0.08, 0], [0, body + 0.3, 0], "light")
    elif kind == "hanging":
        hgt = rng.uniform(0.8, 1.5)
        p.cylinder(0.06, [0, hgt, 0], [0, hgt + 0.03, 0], "dark")
        p.cylinder(pole * 0.5, [0, 0.2, 0], [0, hgt, 0], "dark")
        if rng.random() < 0.5:
            p.frustum(shade_r0 * 1.3, 0.03, [0, 0.0, 0], [0, 0.22, 0], "main")
        else:  # dome shade
            p.revolve(
                [(0.0, 0.0), (shade_r0, 0.0), (shade_r0 * 0.85, 0.4), (shade_r0 * 0.5, 0.8), (0.0, 1.0)],
                [0, 0, 0],
                [0, 0.25, 0],
                "main",
            )
    else:  # tripod floor lamp
        hgt = rng.uniform(1.0, 1.6)
        for k in range(3):
            a = 2 * np.pi * k / 3
            p.cylinder(pole * 1.3, [0.3 * np.sin(a), 0, 0.3 * np.cos(a)], [0, hgt * 0.8, 0], "accent")
        p.cylinder(pole, [0, hgt * 0.8, 0], [0, hgt, 0], "metal")
        p.frustum(shade_r0, shade_r1, [0, hgt - 0.1, 0], [0, hgt + 0.15, 0], "light")
    if rng.random() < 0.3 and kind != "desk":
        p.sphere(0.03, [0, 0.2 if kind == "hanging" else 0.04, 0], "light")


_SKIN = 0.012  # thickness of an airplane's wings, stabilisers and fins


def _airplane(p: _Parts) -> None:
    rng = p.rng
    fighter = rng.random() < 0.3
    length = 1.0
    r = length * rng.uniform(0.035, 0.05 if fighter else 0.075)
    # fuselage along z, nose at +z: a solid of revolution
    profile = [(0.0, 0.0), (r * 0.4, 0.02), (r * 0.9, 0.2), (r, 0.35), (r, 0.75), (r * 0.5, 1.0), (0.0, 1.0)]
    profile = [(rr, 1.0 - t) for rr, t in profile][::-1]  # t=0 tail (thin), t=1 nose
    p.revolve(profile, [0, 0, -length / 2], [0, 0, length / 2], "light")
    span = rng.uniform(0.5, 0.7) if fighter else rng.uniform(0.8, 1.1)
    root, tip = (
        (rng.uniform(0.35, 0.5), rng.uniform(0.02, 0.08))
        if fighter
        else (rng.uniform(0.15, 0.25), rng.uniform(0.05, 0.1))
    )
    sweep = rng.uniform(0.15, 0.35) if fighter else rng.uniform(-0.02, 0.3)
    wing_y = rng.choice([-0.6, 0.0, 0.7]) * r
    wing_z = rng.uniform(-0.15, 0.05)
    dihedral = rng.uniform(-0.03, 0.08)
    _wings(p, wing_z, wing_y, span / 2, root, tip, sweep, dihedral)
    _airplane_tail(p, fighter, r, length)
    if fighter:
        if rng.random() < 0.6:  # side air intakes
            for s in (-1, 1):
                p.box([r * 0.7, r * 1.1, 0.2], [s * r * 1.1, -r * 0.2, 0.1], "dark")
        return
    _airplane_engines(p, r, length, span, wing_y, wing_z, sweep, dihedral)
    if rng.random() < 0.3:  # winglets
        for s in (-1, 1):
            x = s * span / 2
            p.box([0.008, 0.05, tip], [x, wing_y + dihedral * span / 2 + 0.025, wing_z - sweep], "accent")


def _wings(
    p: _Parts,
    z_root: float,
    y: float,
    half_span: float,
    c_root: float,
    c_tip: float,
    sweep: float,
    dihedral: float,
) -> None:
    """A left and a right wing (or stabiliser): flat tapered hulls from the centre line (chord c_root at z_root,
    height y) to the tip (chord c_tip, `sweep` further back, raised by dihedral x half_span)."""
    for s in (-1, 1):
        pts = []
        for dy in (-_SKIN / 2, _SKIN / 2):
            pts += [[0, y + dy, z_root + c_root / 2], [0, y + dy, z_root - c_root / 2]]
            pts += [
                [s * half_span, y + dy + dihedral * half_span, z_root - sweep + c_tip / 2],
                [s * half_span, y + dy + dihedral * half_span, z_root - sweep - c_tip / 2],
            ]
        p.hull(np.array(pts), "main")


def _airplane_tail(p: _Parts, fighter: bool, r: float, length: float) -> None:
    """One fin (two on some fighters) and the horizontal stabilisers, on the fuselage or on top of the fin."""
    rng = p.rng
    tail_z = -length / 2 + 0.08
    t_tail = not fighter and rng.random() < 0.3
    fin_h = rng.uniform(0.12, 0.2)
    fins = [0.0] if not fighter or rng.random() < 0.5 else [-r * 0.8, r * 0.8]
    for x in fins:
        pts = []
        for dx in (-_SKIN / 2, _SKIN / 2):
            pts += [
                [x + dx, r * 0.5, tail_z + 0.15],
                [x + dx, r * 0.5, tail_z - 0.05],
                [x + dx, r + fin_h, tail_z - 0.04],
                [x + dx, r + fin_h, tail_z + 0.04],
            ]
        p.hull(np.array(pts), "accent")
    stab_y = r + fin_h if t_tail else 0.0
    _wings(p, tail_z, stab_y, rng.uniform(0.12, 0.2), 0.1, 0.05, 0.05, 0.0)


def _engine_pod(p: _Parts, x: float, y: float, z: float, radius: float) -> None:
    """A jet engine along z, from z - 0.1 to z + 0.08."""
    p.revolve(
        [(0.0, 0.0), (radius * 0.8, 0.0), (radius, 0.3), (radius * 0.9, 1.0), (0.0, 1.0)],
        [x, y, z - 0.1],
        [x, y, z + 0.08],
        "dark",
    )


def _airplane_engines(
    p: _Parts,
    r: float,
    length: float,
    span: float,
    wing_y: float,
    wing_z: float,
    sweep: float,
    dihedral: float,
) -> None:
    """A nose propeller, two engines beside the tail, or two or four under the wings."""
    rng = p.rng
    engines = rng.choice(["propeller", "under2", "under2", "under4", "rear2"])
    er = rng.uniform(0.02, 0.04)
    if engines == "propeller":  # nose propeller: hub and 2-4 blades
        p.sphere(r * 0.5, [0, 0, length / 2], "dark")
        n_blades = int(rng.integers(2, 5))
        blade = rng.uniform(0.08, 0.14)
        for k in range(n_blades):
            a = np.pi * 2 * k / n_blades
            p.box(
                [0.015, blade, 0.006],
                [blade / 2 * np.sin(a), blade / 2 * np.cos(a), length / 2 + 0.01],
                "dark",
                rotation=_rot_z(-a),
            )
    elif engines == "rear2":  # engines on pylons beside the tail
        for s in (-1, 1):
            _engine_pod(p, s * (r + er * 1.3), r * 0.5, -length / 2 + 0.2, er)
    else:
        positions = [0.3] if engines == "under2" else [0.25, 0.55]
        for f in positions:
            for s in (-1, 1):
                x = s * f * span / 2
                _engine_pod(p, x, wing_y - er * 1.2 + dihedral * abs(x), wing_z - sweep * f + 0.05, er)


def _car(p: _Parts) -> None:
    rng = p.rng
    kind = rng.choice(["sedan", "hatchback", "suv", "pickup", "van", "sports"])
    length = rng.uniform(3.6, 5.0)
    width = rng.uniform(1.6, 1.95)
    wheel_r = rng.uniform(0.28, 0.36) if kind not in ("suv", "pickup") else rng.uniform(0.36, 0.42)
    clearance = wheel_r * rng.uniform(0.4, 0.7)
    body_h = rng.uniform(0.45, 0.6) if kind != "van" else rng.uniform(0.6, 0.8)
    if kind == "sports":
        body_h *= 0.8
    y0, y1 = clearance, clearance + body_h
    nose = rng.uniform(0.05, 0.25)  # slope of the hood front
    pts = []
    for x in (-width / 2, width / 2):
        pts += [
            [x, y0, length / 2],
            [x, y0, -length / 2],
            [x, y1, -length / 2],
            [x, y1, length / 2 - nose * length / 2],
            [x, (y0 + y1) / 2, length / 2],
        ]
    p.hull(np.array(pts), "main")
    front, back, cw, cabin_h = _car_cabin(p, kind, length, width, y1)
    if kind == "pickup":
        _pickup_bed(p, length, width, y1, back)
    wb = length * rng.uniform(0.3, 0.38)
    for z in (-wb, wb):
        for s in (-1, 1):
            x = s * (width / 2 - rng.uniform(0.05, 0.12))
            p.cylinder(wheel_r, [x - 0.11, wheel_r, z], [x + 0.11, wheel_r, z], "dark")
    if rng.random() < 0.25:  # rear spoiler
        p.box([width * 0.9, 0.03, 0.2], [0, y1 + 0.18, -length / 2 + 0.12], "dark")
        for x in (-width * 0.3, width * 0.3):
            p.box([0.04, 0.18, 0.05], [x, y1 + 0.09, -length / 2 + 0.12], "dark")
    if kind in ("suv", "van") and rng.random() < 0.4:  # roof rack
        for x in (-cw * 0.4, cw * 0.4):
            p.box([0.04, 0.05, (front - back) * 0.7], [x, y1 + cabin_h + 0.03, (front + back) / 2], "metal")


def _pickup_bed(p: _Parts, length: float, width: float, y1: float, cabin_back: float) -> None:
    """An open bed behind the cabin, on a body whose top is at y=y1: walls around the rear."""
    wall = 0.05
    bed_h = p.rng.uniform(0.25, 0.4)
    z0, z1 = cabin_back - 0.05, -length / 2
    zc = (z0 + z1) / 2
    for x in (-width / 2 + wall / 2, width / 2 - wall / 2):
        p.box([wall, bed_h, z0 - z1], [x, y1 + bed_h / 2, zc])
    p.box([width, bed_h, wall], [0, y1 + bed_h / 2, z1 + wall / 2])


def _car_cabin(
    p: _Parts, kind: str, length: float, width: float, y1: float
) -> tuple[float, float, float, float]:
    """The cabin (greenhouse) on a body whose top is at y=y1: a trapezoid in the side view extruded across the
    width. Returns its (front z, back z, width, height)."""
    rng = p.rng
    cabin_h = {
        "van": rng.uniform(0.8, 1.1),
        "suv": rng.uniform(0.6, 0.8),
        "sports": rng.uniform(0.3, 0.4),
    }.get(kind, rng.uniform(0.42, 0.55))
    front = {"van": 0.42, "pickup": 0.2, "sports": 0.05}.get(kind, rng.uniform(0.05, 0.2)) * length
    back = {"sedan": -0.25, "hatchback": -0.42, "suv": -0.45, "pickup": -0.1, "van": -0.48, "sports": -0.3}[
        kind
    ] * length
    rake = rng.uniform(0.25, 0.5) * cabin_h
    cw = width * rng.uniform(0.85, 0.95)
    pts = []
    for x in (-cw / 2, cw / 2):
        pts += [
            [x, y1 - 0.01, front],
            [x, y1 - 0.01, back],
            [x, y1 + cabin_h, back + (0.05 if kind in ("suv", "van", "hatchback") else rake)],
            [x, y1 + cabin_h, front - rake],
        ]
    p.hull(np.array(pts), "dark" if rng.random() < 0.3 else "accent")
    return front, back, cw, cabin_h


def _bench(p: _Parts) -> None:
    rng = p.rng
    w, d = rng.uniform(1.0, 2.0), rng.uniform(0.35, 0.55)
    h, th = rng.uniform(0.4, 0.48), rng.uniform(0.03, 0.06)
    if rng.random() < 0.5:
        p.box([w, th, d], [0, h - th / 2, 0])
    else:  # slatted seat
        n = int(rng.integers(3, 7))
        sw = d / n * 0.8
        for z in np.linspace(-d / 2 + sw / 2, d / 2 - sw / 2, n):
            p.box([w, th, sw], [0, h - th / 2, z])
    support = rng.choice(["legs", "panels", "frame"])
    frame = "accent" if rng.random() < 0.6 else "main"
    _bench_support(p, support, w, d, h - th, frame)
    if rng.random() < 0.6:  # backrest
        _bench_back(p, w, d, h, frame)
    if rng.random() < 0.3:  # arms
        for x in (-w / 2 + 0.04, w / 2 - 0.04):
            p.box([0.06, 0.04, d], [x, h + 0.22, 0], frame)
            p.box([0.04, 0.22, 0.04], [x, h + 0.11, d / 2 - 0.05], frame)


def _bench_support(p: _Parts, support: str, w: float, d: float, top: float, frame: str) -> None:
    """What holds a w x d seat whose underside is at y=top: "legs" (2-3 pairs), "panels" or metal A-"frame"s."""
    rng = p.rng
    if support == "legs":
        n_pairs = 2 if w < 1.5 else int(rng.choice([2, 3]))
        r = rng.uniform(0.02, 0.04)
        xs = np.linspace(-w / 2 + 0.08, w / 2 - 0.08, n_pairs)
        for x in xs:
            for z in (-d / 2 + 0.05, d / 2 - 0.05):
                p.box([2 * r, top, 2 * r], [x, top / 2, z], frame)
    elif support == "panels":
        for x in (-w / 2 + 0.1, w / 2 - 0.1):
            p.box([rng.uniform(0.03, 0.08), top, d * 0.9], [x, top / 2, 0], frame)
    else:  # metal A-frames
        r = rng.uniform(0.012, 0.02)
        for x in (-w / 2 + 0.12, w / 2 - 0.12):
            p.cylinder(r, [x, 0, -d / 2], [x, top, 0], "metal")
            p.cylinder(r, [x, 0, d / 2], [x, top, 0], "metal")
            p.cylinder(r, [x, 0.01, -d / 2], [x, 0.01, d / 2], "metal")


def _bench_back(p: _Parts, w: float, d: float, h: float, frame: str) -> None:
    """A backrest on two posts at the rear of the seat (top at y=h): one board or 2-4 rails."""
    rng = p.rng
    bh = rng.uniform(0.25, 0.45)
    for x in (-w / 2 + 0.1, w / 2 - 0.1):
        p.box([0.05, bh + 0.05, 0.04], [x, h + bh / 2, -d / 2 + 0.02], frame)
    if rng.random() < 0.5:
        p.box([w, bh * 0.7, 0.03], [0, h + bh * 0.55, -d / 2 + 0.04])
    else:
        for y in np.linspace(h + 0.08, h + bh, int(rng.integers(2, 5))):
            p.box([w, 0.06, 0.03], [0, y, -d / 2 + 0.04])


def _cabinet(p: _Parts) -> None:
    rng = p.rng
    w, hgt, d = rng.uniform(0.4, 1.2), rng.uniform(0.5, 2.0), rng.uniform(0.35, 0.6)
    base = rng.choice(["plinth", "legs", "none"])
    y0 = {"plinth": rng.uniform(0.05, 0.1), "legs": rng.uniform(0.1, 0.2), "none": 0.0}[base]
    if base == "plinth":
        p.box([w * 0.95, y0, d * 0.9], [0, y0 / 2, 0], "dark")
    elif base == "legs":
        _legs(p, [-w / 2 + 0.04, w / 2 - 0.04], [-d / 2 + 0.04, d / 2 - 0.04], y0, 0.02, True, 0.0, "dark")
    wall = rng.uniform(0.015, 0.03)
    body_h = hgt - y0
    yc = y0 + body_h / 2
    front = rng.choice(["doors", "drawers", "open", "mixed"])
    if front == "open":  # bookcase: side, top, bottom and back panels plus shelves
        for x in (-w / 2 + wall / 2, w / 2 - wall / 2):
            p.box([wall, body_h, d], [x, yc, 0])
        p.box([w, wall, d], [0, y0 + wall / 2, 0])
        p.box([w, wall, d], [0, hgt - wall / 2, 0])
        p.box([w, body_h, wall], [0, yc, -d / 2 + wall / 2])
        for y in np.linspace(y0, hgt, int(rng.integers(2, 6)) + 1)[1:-1]:
            p.box([w - 2 * wall, wall, d - wall], [0, y, wall / 2], "accent")
        return
    p.box([w, body_h, d], [0, yc, 0])
    if front in ("doors", "mixed"):
        y_lo = y0 if front == "doors" else y0 + body_h * 0.5
        n_doors = int(rng.choice([1, 2])) if w < 0.8 else 2
        dw = w / n_doors
        for k in range(n_doors):
            x = -w / 2 + dw * (k + 0.5)
            p.box([dw - 0.01, hgt - y_lo - 0.01, 0.02], [x, (y_lo + hgt) / 2, d / 2 + 0.01], "accent")
            hx = x + (dw / 2 - 0.05) * (1 if k == 0 and n_doors == 2 else -1 if n_doors == 2 else 1)
            p.box([0.015, 0.12, 0.03], [hx, (y_lo + hgt) / 2, d / 2 + 0.035], "metal")
    if front in ("drawers", "mixed"):
        y_hi = hgt if front == "drawers" else y0 + body_h * 0.5
        n = int(rng.integers(2, 6))
        dh = (y_hi - y0) / n
        for k in range(n):
            y = y0 + dh * (k + 0.5)
            p.box([w - 0.01, dh - 0.01, 0.02], [0, y, d / 2 + 0.01], "accent")
            p.box([min(0.15, w * 0.3), 0.015, 0.03], [0, y, d / 2 + 0.035], "metal")


def _display(p: _Parts) -> None:
    rng = p.rng
    aspect = rng.choice([16 / 9, 16 / 10, 4 / 3, 21 / 9])
    w = rng.uniform(0.45, 0.8)
    h = w / aspect
    crt = rng.random() < 0.15
    stand = rng.choice(["neck", "neck", "feet", "none"])
    y_mid = h / 2 + (rng.uniform(0.08, 0.2) if stand != "none" else 0.0)
    tilt = rng.uniform(0.0, 0.15)
    screen = _Parts(rng)
    screen.colors = p.colors
    t = rng.uniform(0.015, 0.05)
    screen.box([w, h, t], [0, 0, 0], "dark")
    screen.box([w * 0.94, h * 0.9, 0.005], [0, h * 0.02, t / 2], [0.05, 0.06, 0.08])
    if crt:  # deep tapered back
        depth = w * rng.uniform(0.5, 0.8)
        pts = [[sx * w / 2, sy * h / 2, -t / 2] for sx in (-1, 1) for sy in (-1, 1)]
        pts += [[sx * w / 4, sy * h / 4, -t / 2 - depth] for sx in (-1, 1) for sy in (-1, 1)]
        screen.hull(np.array(pts), "light")
    elif rng.random() < 0.5:  # a thicker bump behind the panel
        screen.box([w * 0.5, h * 0.5, 0.04], [0, 0, -t / 2 - 0.02], "dark")
    transform = np.eye(4)
    transform[:3, :3] = _rot_x(-tilt)
    transform[:3, 3] = [0, y_mid, 0]
    p.meshes += [m.apply_transform(transform) for m in screen.meshes]
    if stand == "neck":
        neck_r = rng.uniform(0.015, 0.04)
        z = -t / 2 - (0.05 if not crt else 0.0)
        if rng.random() < 0.5:
            p.cylinder(neck_r, [0, 0.02, z], [0, y_mid, z], "metal")
        else:
            p.box([neck_r * 3, y_mid, 0.02], [0, y_mid / 2, z], "metal")
        if rng.random() < 0.5:
            p.cylinder(rng.uniform(0.1, 0.16), [0, 0, z], [0, 0.02, z], "metal")
        else:
            p.box([rng.uniform(0.2, 0.35), 0.02, rng.uniform(0.15, 0.22)], [0, 0.01, z], "metal")
    elif stand == "feet":
        for x in (-w * 0.38, w * 0.38):
            p.cylinder(0.012, [x, 0, 0.06], [x, y_mid - h / 2 + 0.02, 0], "metal")
            p.cylinder(0.012, [x, 0, -0.08], [x, y_mid - h / 2 + 0.02, 0], "metal")


def _loudspeaker(p: _Parts) -> None:
    rng = p.rng
    kind = rng.choice(["box", "box", "tower", "cylinder", "tapered"])
    if kind == "cylinder":
        r, h = rng.uniform(0.06, 0.12), rng.uniform(0.15, 0.35)
        p.cylinder(r, [0, 0, 0], [0, h, 0])
        p.cylinder(r * 0.9, [0, h, 0], [0, h + 0.01, 0], "dark")
        if rng.random() < 0.5:
            p.cylinder(r * 1.02, [0, 0.01, 0], [0, h * 0.8, 0], "accent")  # fabric band
        return
    w = rng.uniform(0.15, 0.35)
    h = rng.uniform(0.9, 1.2) if kind == "tower" else rng.uniform(0.22, 0.5)
    d = rng.uniform(0.18, 0.35)
    y0 = rng.uniform(0.02, 0.06) if rng.random() < 0.5 else 0.0
    if kind == "tapered":
        pts = [[sx * w / 2, y, sz * d / 2] for sx in (-1, 1) for sz in (-1, 1) for y in (y0,)]
        pts += [[sx * w / 3, y0 + h, sz * d / 3] for sx in (-1, 1) for sz in (-1, 1)]
        p.hull(np.array(pts))
        front_z = d / 2 - 0.001
    else:
        p.box([w, h, d], [0, y0 + h / 2, 0])
        front_z = d / 2
    if y0 > 0:
        _legs(p, [-w / 2 + 0.02, w / 2 - 0.02], [-d / 2 + 0.02, d / 2 - 0.02], y0, 0.01, False, 0.0, "metal")
    n = int(rng.integers(1, 4)) if kind != "tower" else int(rng.integers(2, 5))
    radii = np.sort(rng.uniform(0.02, min(w, h / n) * 0.42, n))  # tweeter on top, woofers below
    ys = np.linspace(y0 + h * 0.8, y0 + h * 0.25, n)
    scale = 0.75 if kind == "tapered" else 1.0
    for r, y in zip(radii, ys, strict=True):
        p.cylinder(r * scale, [0, y, front_z - 0.01], [0, y, front_z + 0.012], "dark")
        p.cylinder(r * 0.35 * scale, [0, y, front_z], [0, y, front_z + 0.02], "metal")
    if rng.random() < 0.4:  # bass port
        p.cylinder(0.02, [0, y0 + h * 0.08, front_z - 0.01], [0, y0 + h * 0.08, front_z + 0.005], "dark")


def _rifle(p: _Parts) -> None:
    rng = p.rng
    length = 1.0
    barrel_len = rng.uniform(0.35, 0.5)
    rb = rng.uniform(0.007, 0.013)
    recv_len, recv_h = rng.uniform(0.18, 0.28), rng.uniform(0.05, 0.08)
    z_recv = 0.0
    p.box([0.04, recv_h, recv_len], [0, 0, z_recv], "dark")
    z_front = z_recv + recv_len / 2
    p.cylinder(rb, [0, recv_h * 0.15, z_front], [0, recv_h * 0.15, z_front + barrel_len], "metal")
    if rng.random() < 0.6:  # handguard around the rear part of the barrel
        hg = barrel_len * rng.uniform(0.4, 0.7)
        p.box([0.045, recv_h * 0.7, hg], [0, 0, z_front + hg / 2], "main")
    # stock: a tapered hull behind the receiver, straight or dropped
    stock_len = length - barrel_len - recv_len
    drop = rng.uniform(0.0, 0.06)
    z_back = z_recv - recv_len / 2
    pts = [[sx * 0.02, y, z_back] for sx in (-1, 1) for y in (-recv_h / 2, recv_h / 2)]
    butt_h = rng.uniform(0.1, 0.15)
    pts += [
        [sx * 0.022, y - drop, z_back - stock_len]
        for sx in (-1, 1)
        for y in (-butt_h + recv_h / 2, recv_h / 2)
    ]
    if rng.random() < 0.3:  # skeleton stock: two thin rails instead of a solid stock
        p.cylinder(
            0.008, [0, recv_h / 2 - 0.01, z_back], [0, recv_h / 2 - drop - 0.01, z_back - stock_len], "main"
        )
        p.cylinder(
            0.008, [0, -recv_h / 2, z_back], [0, -butt_h + recv_h / 2 - drop, z_back - stock_len], "main"
        )
        p.box([0.04, butt_h, 0.02], [0, recv_h / 2 - drop - butt_h / 2, z_back - stock_len], "main")
    else:
        p.hull(np.array(pts), "main")
    # pistol grip
    p.box([0.03, 0.09, 0.035], [0, -recv_h / 2 - 0.04, z_back + 0.03], "main", rotation=_rot_x(-0.35))
    if rng.random() < 0.6:  # magazine, straight or curved (two segments)
        mz = z_recv + recv_len * 0.15
        mh = rng.uniform(0.06, 0.12)
        p.box(
            [0.025, mh, 0.04], [0, -recv_h / 2 - mh / 2, mz], "dark", rotation=_rot_x(rng.uniform(-0.1, 0.25))
        )
        if rng.random() < 0.5:
            p.box([0.025, mh * 0.6, 0.04], [0, -recv_h / 2 - mh, mz + 0.02], "dark", rotation=_rot_x(0.45))
    if rng.random() < 0.5:  # scope on two mounts
        sr, sl = rng.uniform(0.012, 0.02), rng.uniform(0.12, 0.2)
        ys = recv_h / 2 + sr + 0.015
        p.cylinder(sr, [0, ys, z_recv - sl / 2], [0, ys, z_recv + sl / 2], "dark")
        p.frustum(sr, sr * 1.5, [0, ys, z_recv + sl / 2], [0, ys, z_recv + sl / 2 + 0.03], "dark")
        for z in (z_recv - sl * 0.3, z_recv + sl * 0.3):
            p.box([0.015, 0.02, 0.015], [0, recv_h / 2 + 0.01, z], "metal")
    elif rng.random() < 0.5:  # iron sights
        p.box([0.008, 0.02, 0.01], [0, recv_h * 0.15 + rb + 0.01, z_front + barrel_len - 0.02], "metal")
    if rng.random() < 0.3:  # bipod
        zb = z_front + barrel_len * 0.6
        for s in (-1, 1):
            p.cylinder(0.005, [0, 0, zb], [s * 0.04, -0.16, zb + 0.03], "metal")


def _telephone(p: _Parts) -> None:
    kind = p.rng.choice(["smartphone", "smartphone", "smartphone", "desk", "feature"])
    {"smartphone": _smartphone, "desk": _desk_phone, "feature": _feature_phone}[kind](p)


def _smartphone(p: _Parts) -> None:
    """A rounded slab with a screen and often a camera bump, standing upright, screen towards +z."""
    rng = p.rng
    w, h, t = rng.uniform(0.065, 0.08), rng.uniform(0.13, 0.165), rng.uniform(0.007, 0.011)
    slab = _Parts(rng)
    slab.colors = p.colors
    _slab(slab, [w, t, h], [0, 0, 0], rng.uniform(0.004, 0.012), "main")
    slab.box([w * 0.92, 0.001, h * 0.9], [0, t / 2, 0], [0.05, 0.05, 0.07])
    if rng.random() < 0.7:  # camera bump, upper back (slab z maps to -y before the lift)
        slab.box([w * 0.35, 0.003, w * 0.35], [-w * 0.25, -t / 2 - 0.001, -h * 0.35], "dark")
    transform = np.eye(4)
    transform[:3, :3] = _rot_x(np.pi / 2)
    transform[:3, 3] = [0, h / 2, 0]
    p.meshes += [m.apply_transform(transform) for m in slab.meshes]


def _desk_phone(p: _Parts) -> None:
    """A wedge-shaped base with a handset across its back and a 3 x 4 keypad."""
    rng = p.rng
    w, d = rng.uniform(0.18, 0.24), rng.uniform(0.18, 0.24)
    hf, hb = rng.uniform(0.03, 0.05), rng.uniform(0.07, 0.1)
    pts = [[sx * w / 2, 0, sz * d / 2] for sx in (-1, 1) for sz in (-1, 1)]
    pts += [[sx * w / 2, hf, d / 2] for sx in (-1, 1)] + [[sx * w / 2, hb, -d / 2] for sx in (-1, 1)]
    p.hull(np.array(pts))
    hl = w * rng.uniform(0.9, 1.1)
    y = hb + 0.025
    p.cylinder(0.015, [-hl / 2 + 0.03, y, -d * 0.3], [hl / 2 - 0.03, y, -d * 0.3], "dark")
    for x in (-hl / 2 + 0.03, hl / 2 - 0.03):
        p.box([0.05, 0.03, 0.045], [x, y - 0.01, -d * 0.3], "dark")
    for i in range(3):
        for j in range(4):
            p.box(
                [0.02, 0.01, 0.015],
                [(i - 1) * 0.03, hf + (hb - hf) * (0.25 + 0.12 * j), d * 0.35 - 0.035 * j],
                "light",
            )


def _feature_phone(p: _Parts) -> None:
    """A feature phone with a keypad, optionally a flip phone (upper half opened about the hinge), some with an
    antenna."""
    rng = p.rng
    w, h, t = rng.uniform(0.045, 0.055), rng.uniform(0.1, 0.12), rng.uniform(0.012, 0.02)
    flip = rng.random() < 0.4
    lower = h / 2 if flip else h
    p.box([w, lower, t], [0, lower / 2, 0])
    for i in range(3):
        for j in range(4):
            p.box([0.009, 0.006, 0.003], [(i - 1) * 0.013, 0.012 + j * 0.01, t / 2 + 0.001], "light")
    if flip:  # upper half opened about the hinge
        upper = _Parts(rng)
        upper.colors = p.colors
        upper.box([w, h / 2, t * 0.8], [0, h / 4, 0])
        upper.box([w * 0.8, h * 0.3, 0.002], [0, h / 4, t * 0.4], [0.05, 0.05, 0.07])
        transform = np.eye(4)
        transform[:3, :3] = _rot_x(rng.uniform(0.1, 0.35))
        transform[:3, 3] = [0, lower, -t * 0.3]
        p.meshes += [m.apply_transform(transform) for m in upper.meshes]
    else:
        p.box([w * 0.8, h * 0.3, 0.002], [0, h * 0.72, t / 2], [0.05, 0.05, 0.07])
    if rng.random() < 0.5:
        p.cylinder(
            0.004,
            [w * 0.3, h * (0.5 if flip else 1.0), 0],
            [w * 0.3, h * (0.5 if flip else 1.0) + 0.04, 0],
            "dark",
        )


def _vessel(p: _Parts) -> None:
    rng = p.rng
    kind = rng.choice(["ship", "sailboat", "speedboat", "submarine"])
    if kind == "submarine":
        length, r = 1.0, rng.uniform(0.05, 0.08)
        p.revolve(
            [(0.0, 0.0), (r * 0.3, 0.02), (r, 0.15), (r, 0.75), (r * 0.4, 0.97), (0.0, 1.0)],
            [0, r, length / 2],
            [0, r, -length / 2],
            "dark",
        )
        tw, th = rng.uniform(0.08, 0.14), rng.uniform(0.06, 0.1)
        _slab(p, [0.03, th, tw], [0, 2 * r + th / 2 - 0.01, rng.uniform(0.05, 0.2)], 0.012, "dark")
        fin = [
            [dx, r + dy, -length / 2 + 0.08 + dz]
            for dx in (-0.12, 0.12)
            for dy in (-0.003, 0.003)
            for dz in (0.0, 0.05)
        ]
        p.hull(np.array(fin), "accent")
        return
    length = {
        "ship": rng.uniform(1.0, 1.6),
        "sailboat": rng.uniform(0.8, 1.2),
        "speedboat": rng.uniform(0.6, 0.9),
    }[kind]
    beam = length * rng.uniform(0.18, 0.3)
    depth = beam * rng.uniform(0.4, 0.7)
    bow = length * rng.uniform(0.15, 0.3)
    # hull: pointed bow at +z, flat deck at y=depth, narrower keel at y=0
    deck = [[sx * beam / 2, depth, z] for sx in (-1, 1) for z in (-length / 2, length / 2 - bow)] + [
        [0, depth, length / 2]
    ]
    keel_w = beam * rng.uniform(0.1, 0.6)
    keel = [
        [sx * keel_w / 2, 0, z] for sx in (-1, 1) for z in (-length / 2 + 0.05, length / 2 - bow * 1.4)
    ] + [[0, depth * 0.3, length / 2 - 0.02]]
    p.hull(np.array(deck + keel), "main")
    if kind == "ship":
        n_blocks = int(rng.integers(1, 4))
        z = rng.uniform(-0.25, 0.05) * length
        y = depth
        for k in range(n_blocks):
            bw, bl, bh = (
                beam * (0.8 - 0.15 * k),
                length * rng.uniform(0.12, 0.3) * (1 - 0.2 * k),
                rng.uniform(0.04, 0.08),
            )
            p.box([bw, bh, bl], [0, y + bh / 2, z], "light")
            y += bh
        for f in range(int(rng.integers(0, 3))):
            fz = z - length * 0.1 - f * length * 0.08
            p.frustum(beam * 0.09, beam * 0.07, [0, depth, fz], [0, y + 0.08, fz], "accent")
        if rng.random() < 0.7:
            p.cylinder(0.005, [0, y, z], [0, y + rng.uniform(0.1, 0.25), z], "dark")
    elif kind == "sailboat":
        mast_h = length * rng.uniform(0.9, 1.4)
        mz = length * rng.uniform(0.0, 0.15)
        p.cylinder(0.006, [0, depth, mz], [0, depth + mast_h, mz], "metal")
        boom = length * rng.uniform(0.3, 0.45)
        main = [[dx, depth + 0.05, mz - 0.01] for dx in (-0.002, 0.002)]
        main += [[dx, depth + mast_h * 0.95, mz - 0.01] for dx in (-0.002, 0.002)]
        main += [[dx, depth + 0.05, mz - boom] for dx in (-0.002, 0.002)]
        p.hull(np.array(main), "light")
        p.cylinder(0.005, [0, depth + 0.05, mz], [0, depth + 0.05, mz - boom], "metal")
        if rng.random() < 0.7:  # jib
            jib = [[dx, depth + mast_h * 0.8, mz + 0.01] for dx in (-0.002, 0.002)]
            jib += [[dx, depth + 0.03, mz + 0.01] for dx in (-0.002, 0.002)]
            jib += [[dx, depth + 0.03, length / 2 - bow * 0.5] for dx in (-0.002, 0.002)]
            p.hull(np.array(jib), "accent")
        if rng.random() < 0.5:
            p.box([beam * 0.5, 0.05, length * 0.2], [0, depth + 0.025, -length * 0.2], "light")
    else:  # speedboat: low cabin with a raked windshield
        cz = rng.uniform(-0.05, 0.15) * length
        ws = [[sx * beam * 0.45, depth, cz + 0.05] for sx in (-1, 1)] + [
            [sx * beam * 0.45, depth, cz - 0.03] for sx in (-1, 1)
        ]
        ws += [[sx * beam * 0.42, depth + 0.07, cz - 0.02] for sx in (-1, 1)] + [
            [sx * beam * 0.42, depth + 0.07, cz - 0.04] for sx in (-1, 1)
        ]
        p.hull(np.array(ws), [0.3, 0.35, 0.4])
        if rng.random() < 0.5:
            p.box([beam * 0.7, 0.05, length * 0.2], [0, depth + 0.025, cz - length * 0.12], "light")
        p.box([0.06, 0.1, 0.05], [0, depth * 0.5, -length / 2 - 0.02], "dark")  # outboard motor


#: category name -> family function (adds parts to a `_Parts`)
FAMILIES: dict[str, Callable[[_Parts], None]] = {
    "airplane": _airplane,
    "bench": _bench,
    "cabinet": _cabinet,
    "car": _car,
    "chair": _chair,
    "display": _display,
    "lamp": _lamp,
    "loudspeaker": _loudspeaker,
    "rifle": _rifle,
    "sofa": _sofa,
    "table": _table,
    "telephone": _telephone,
    "vessel": _vessel,
}


def generate_shape(category: str, index: int, seed: int = 0) -> trimesh.Trimesh:
    """Shape number `index` of a category's family: a pure function of (category, index, seed).

    Args:
        category: one of `FAMILIES` (a short name, or a synset id of the 13 classes).
        index: shape number (any non-negative int).
        seed: dataset seed.

    Returns:
        trimesh.Trimesh with per-face colours, Y up, in metres (not normalised), a union of closed parts.
    """
    from aonet.data.categories import NAMES, resolve_category
    from aonet.errors import AonetError

    name = NAMES.get(resolve_category(category), category)
    if name not in FAMILIES:
        raise AonetError(f"no synthetic family for {category!r}: choose from {', '.join(FAMILIES)}")
    rng = np.random.default_rng([seed, list(FAMILIES).index(name), index])
    parts = _Parts(rng)
    FAMILIES[name](parts)
    return parts.mesh()
