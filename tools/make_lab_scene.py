#!/usr/bin/env python3
"""Writes the second bundled simulator scene, assets/sim/lab/: a scene a policy trained on
assets/sim/default/ has never seen.

    python3 tools/make_lab_scene.py            # (numpy + Pillow)

recreates every file of assets/sim/lab/ but README.md, deterministically (fixed seeds):

- chair.obj: the target, a chair unlike builtin:chair: rounded seat 0.40 x 0.42 m with its top at
  0.46 m, four thin round legs (the front pair splayed), two rear posts leaning back, a curved top
  rail and three slats up to 0.86 m, side stretchers. y-up OBJ (v, vt, f); its front (the side
  one sits from) faces +x after the y-up conversion, like builtin:chair (back at -x).
- chair_wood.jpg: a pale wood grain the chair's colour multiplies (painted wood).
- floor_planks.jpg, wall_brick.jpg, wall_stripes.jpg, wall_poster.jpg, wall_panels.jpg: floor and
  the walls at -y, +x, +y, -x, all procedural (no photographs, nothing external).
- scene.json: a 5 x 7 m room, the chair at (0.6, -0.4) turned 125 degrees, the goal 1.0 m in
  front of it looking back at it, four distractors. The script checks the layout: distractors at
  least 1.3 m from the chair and 1.8 m (start radius 1.2 m + half the 1.1 m body, rounded up)
  from the goal, every footprint at least 0.8 m inside the walls, and the start region inside
  the room.
"""

import json
import math
import os
import sys

import numpy as np
from PIL import Image, ImageDraw

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "assets", "sim", "lab")
JPEG_LIMIT = 12000  # bytes, under 12 KB

# ---------------------------------------------------------------------------------------------
# Layout (world frame: metres, z up, yaw counter-clockwise from +x).

ROOM_MIN = (-2.0, -3.5)
ROOM_MAX = (3.0, 3.5)
ROOM_HEIGHT = 2.8
CHAIR_POS = (0.6, -0.4)
CHAIR_YAW = 125.0
GOAL_DIST = 1.0
START_RADIUS = 1.2
BODY_HALF = 0.6  # half the 1.1 m body length, rounded up
WALL_MARGIN = 0.8
# (mesh, position, yaw_deg, scale, colour)
DISTRACTORS = [
    ("builtin:table", (1.6, 2.2), 90.0, (1.0, 1.0, 1.0), (235, 235, 225)),
    ("builtin:box", (0.5, -2.45), 10.0, (0.4, 0.4, 1.25), (230, 190, 40)),
    ("builtin:box", (-0.8, -2.2), -35.0, (0.6, 0.4, 0.45), (90, 140, 120)),
    ("builtin:box", (-0.9, 2.4), 20.0, (0.45, 0.45, 0.7), (120, 70, 150)),
]


def goal_pose():
    """1.0 m in front of the chair's front (its +x turned by its yaw), facing the chair."""
    a = math.radians(CHAIR_YAW)
    x = CHAIR_POS[0] + GOAL_DIST * math.cos(a)
    y = CHAIR_POS[1] + GOAL_DIST * math.sin(a)
    yaw = (CHAIR_YAW + 180.0 + 180.0) % 360.0 - 180.0
    return round(x, 4), round(y, 4), round(yaw, 4)


# ---------------------------------------------------------------------------------------------
# The chair, built in the world-style frame (x front, y left, z up), written y-up.


class MeshBuilder:
    def __init__(self):
        self.v, self.vt, self.f = [], [], []

    def vert(self, p, uv):
        self.v.append(p)
        self.vt.append(uv)
        return len(self.v)  # 1-based

    def face(self, idx):
        self.f.append(list(idx))

    def triangles(self):
        return sum(len(f) - 2 for f in self.f)

    def tube(self, a, b, r, sides=6, caps=True):
        """A prism of `sides` sides from point a to point b, radius r."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        d = b - a
        length = float(np.linalg.norm(d))
        d /= length
        ref = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(d, ref)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        ring_a, ring_b = [], []
        for k in range(sides + 1):  # the seam repeats for the texture coordinates
            t = 2 * math.pi * k / sides
            off = r * (math.cos(t) * e1 + math.sin(t) * e2)
            u = k / sides
            ring_a.append(self.vert(a + off, (u * 0.25, 0.0)))
            ring_b.append(self.vert(b + off, (u * 0.25, length)))
        for k in range(sides):
            self.face([ring_a[k], ring_a[k + 1], ring_b[k + 1], ring_b[k]])
        if caps:
            self.face(ring_a[:sides][::-1])
            self.face(ring_b[:sides])

    def box(self, lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        c = lambda i: [hi[0] if i & 1 else lo[0], hi[1] if i & 2 else lo[1], hi[2] if i & 4 else lo[2]]
        for q in ([0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]):
            uv = [(0, 0), (1, 0), (1, 1), (0, 1)]
            self.face([self.vert(c(i), (uv[j][0] * 0.3, uv[j][1] * 0.3)) for j, i in enumerate(q)])

    def oriented_box(self, centre, along, width, length, depth, up=(0.0, 0.0, 1.0)):
        """A box centred on `centre`, `length` along the horizontal direction `along`, `width`
        along `up`, `depth` across both."""
        centre, along, up = (np.asarray(x, float) for x in (centre, along, up))
        along /= np.linalg.norm(along)
        up /= np.linalg.norm(up)
        across = np.cross(up, along)
        pts = []
        for i in range(8):
            sa = 0.5 if i & 1 else -0.5
            sb = 0.5 if i & 2 else -0.5
            sc = 0.5 if i & 4 else -0.5
            pts.append(centre + sa * length * along + sb * depth * across + sc * width * up)
        for q in ([0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]):
            uv = [(0, 0), (1, 0), (1, 1), (0, 1)]
            self.face([self.vert(pts[i], (uv[j][0] * 0.3, uv[j][1] * 0.3)) for j, i in enumerate(q)])

    def write_obj(self, path):
        lines = ["# lastmeter lab scene: a chair with a rounded seat, thin legs and a slatted curved back.",
                 "# Generated by tools/make_lab_scene.py. y-up; the front (sat on from) faces +x.",
                 f"# {len(self.v)} vertices, {self.triangles()} triangles."]
        for x, y, z in self.v:
            # World (x front, y left, z up) -> y-up OBJ (x, z, -y); the loader maps it back.
            lines.append(f"v {x:.4f} {z:.4f} {-y:.4f}")
        for u, w in self.vt:
            lines.append(f"vt {u:.4f} {w:.4f}")
        for f in self.f:
            lines.append("f " + " ".join(f"{i}/{i}" for i in f))
        with open(path, "w") as fh:
            fh.write("\n".join(lines) + "\n")


def make_chair():
    m = MeshBuilder()
    seat_top, seat_t = 0.46, 0.035
    sx, sy = 0.20, 0.21  # half depth (x), half width (y): 0.40 x 0.42 m
    # Seat: a superellipse (rounded square), 16 points, top and bottom faces and the rim.
    n, pw = 16, 4.0
    outline = []
    for k in range(n):
        t = 2 * math.pi * (k + 0.5) / n
        c, s = math.cos(t), math.sin(t)
        outline.append((sx * math.copysign(abs(c) ** (2 / pw), c), sy * math.copysign(abs(s) ** (2 / pw), s)))
    top = [m.vert((x, y, seat_top), (0.5 + x, 0.5 + y)) for x, y in outline]
    bot = [m.vert((x, y, seat_top - seat_t), (0.5 + x, 0.5 + y)) for x, y in outline]
    m.face(top)
    m.face(bot[::-1])
    for k in range(n):
        j = (k + 1) % n
        m.face([bot[k], bot[j], top[j], top[k]])

    under = seat_top - seat_t
    leg_r = 0.014
    # Front legs, splayed forward and out a little.
    for y in (-1, 1):
        m.tube((0.19, y * 0.20, 0.0), (0.15, y * 0.165, under), leg_r)
    # Rear legs: vertical to the seat, then the posts lean back to the top of the back.
    back_top = seat_top + 0.40
    for y in (-1, 1):
        m.tube((-0.16, y * 0.18, 0.0), (-0.15, y * 0.17, under), leg_r)
        m.tube((-0.15, y * 0.17, under), (-0.20, y * 0.175, back_top), 0.016)
    # Side stretchers between the front and rear legs.
    for y in (-1, 1):
        m.tube((0.17, y * 0.185, 0.16), (-0.155, y * 0.178, 0.16), 0.009, sides=4, caps=False)
    # Front stretcher.
    m.tube((0.172, -0.184, 0.12), (0.172, 0.184, 0.12), 0.009, sides=4, caps=False)

    # Curved top rail: an arc bowing backwards (-x) between the posts, 6 segments.
    def rail_point(t, z):
        # t in [-1, 1] across the width; the posts lean, so x follows the height.
        lean = -0.15 - 0.05 * (z - under) / (back_top - under)
        return np.array([lean - 0.035 * (1 - t * t), t * 0.175, z])

    segs = 6
    for z, h in ((back_top - 0.045, 0.07), (seat_top + 0.12, 0.03)):
        for k in range(segs):
            t0, t1 = -1 + 2 * k / segs, -1 + 2 * (k + 1) / segs
            p0, p1 = rail_point(t0, z), rail_point(t1, z)
            along = p1 - p0
            m.oriented_box((p0 + p1) / 2, along, h, float(np.linalg.norm(along)) + 0.004, 0.02)
    # Three vertical slats between the lower and the top rail.
    for t in (-0.5, 0.0, 0.5):
        z0, z1 = seat_top + 0.135, back_top - 0.08
        p0, p1 = rail_point(t, z0), rail_point(t, z1)
        m.tube(p0, p1, 0.012, sides=4, caps=False)
    return m


# ---------------------------------------------------------------------------------------------
# Textures.


def save_jpeg(img, name, quality=80):
    path = os.path.join(OUT, name)
    q = quality
    while True:
        img.save(path, "JPEG", quality=q, optimize=True)
        if os.path.getsize(path) < JPEG_LIMIT or q <= 40:
            break
        q -= 5
    size = os.path.getsize(path)
    assert size < JPEG_LIMIT, f"{name}: {size} bytes"
    return size


def smooth_noise(rng, h, w, cells):
    """Value noise: a coarse random grid upsampled bilinearly (tileable), in [0, 1]."""
    g = rng.random((cells, cells))
    ys = np.arange(h) * cells / h
    xs = np.arange(w) * cells / w
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    fy, fx = (ys - y0)[:, None], (xs - x0)[None, :]
    fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
    y1, x1 = (y0 + 1) % cells, (x0 + 1) % cells
    a = g[y0][:, x0]
    b = g[y0][:, x1]
    c = g[y1][:, x0]
    d = g[y1][:, x1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def to_img(a):
    return Image.fromarray(np.clip(a * 255 + 0.5, 0, 255).astype(np.uint8), "RGB")


def floor_planks(rng):
    """Light oak planks running along x, staggered joints."""
    h = w = 256
    planks = 8
    ph = h // planks
    img = np.zeros((h, w, 3))
    yy, xx = np.mgrid[0:h, 0:w]
    grain = smooth_noise(rng, h, w, 32)
    oak = np.array([0.80, 0.62, 0.40])
    for p in range(planks):
        rows = slice(p * ph, (p + 1) * ph)
        tone = 0.85 + 0.25 * rng.random()
        # Grain: stretched streaks along x.
        streak = 0.5 + 0.5 * np.sin((yy[rows] * 0.9 + 6 * grain[rows] + rng.random() * 10) * 1.3)
        img[rows] = oak * tone * (0.88 + 0.12 * streak[..., None])
        # One joint per plank, staggered.
        j = int(rng.integers(0, w))
        img[rows, max(j - 1, 0):j + 1] *= 0.55
    img[::ph] *= 0.5
    img[ph - 1::ph] *= 0.75
    return to_img(img)


def wall_brick(rng):
    """Red bricks in running bond with pale mortar."""
    h = w = 256
    bh, bw = 32, 64
    mortar = np.array([0.80, 0.78, 0.72])
    img = np.tile(mortar, (h, w, 1)).astype(float)
    speck = smooth_noise(rng, h, w, 64)
    for r in range(h // bh):
        off = (bw // 2) * (r % 2)
        for c in range(-1, w // bw + 1):
            x0 = c * bw + off
            base = np.array([0.62, 0.26, 0.18]) * (0.8 + 0.35 * rng.random())
            y0 = r * bh
            xs = [x % w for x in range(x0 + 3, x0 + bw - 2)]
            img[y0 + 3:y0 + bh - 2, xs] = base
    img *= (0.9 + 0.2 * speck)[..., None]
    return to_img(img)


def wall_stripes(rng):
    """Cream and sage vertical stripes with a thin gold line (wallpaper)."""
    h, w = 256, 256
    x = np.arange(w)
    period = 64
    phase = x % period
    cream = np.array([0.93, 0.90, 0.80])
    sage = np.array([0.62, 0.72, 0.60])
    gold = np.array([0.80, 0.66, 0.30])
    row = np.where((phase < 28)[:, None], sage, cream)
    row[(phase == 30) | (phase == 31) | (phase == 62)] = gold
    img = np.tile(row, (h, 1, 1))
    img *= (0.95 + 0.05 * smooth_noise(rng, h, w, 16))[..., None]
    return to_img(img)


def wall_poster(rng):
    """A plain light-blue painted wall with one framed abstract poster: 160 x 320 texels, so
    with the scene's 1.4 m wall tile one copy spans the whole 2.8 m wall height (one row of
    posters, 0.56 x 0.77 m, their centres about 1.5 m up)."""
    w, h = 160, 320
    img = Image.new("RGB", (w, h), (172, 196, 214))
    d = ImageDraw.Draw(img)
    x0, y0, x1, y1 = 52, 100, 116, 188
    d.rectangle([x0 - 4, y0 - 4, x1 + 4, y1 + 4], fill=(40, 40, 45))
    d.rectangle([x0, y0, x1, y1], fill=(245, 240, 228))
    d.ellipse([x0 + 8, y0 + 12, x0 + 44, y0 + 48], fill=(220, 90, 50))
    d.rectangle([x0 + 28, y0 + 38, x1 - 7, y0 + 66], fill=(40, 80, 150))
    d.polygon([(x0 + 6, y1 - 6), (x0 + 30, y0 + 54), (x0 + 52, y1 - 6)], fill=(240, 190, 40))
    for k in range(3):
        d.line([x0 + 6, y0 + 4 + 2 * k, x1 - 20, y0 + 4 + 2 * k], fill=(60, 60, 60))
    # A skirting board at the bottom (the last 0.09 m).
    d.rectangle([0, h - 10, w, h], fill=(235, 235, 230))
    a = np.asarray(img, float) / 255
    a *= (0.96 + 0.04 * smooth_noise(rng, h, w, 8))[..., None]
    return to_img(a)


def wall_panels(rng):
    """Dark walnut panelling: vertical boards with a lighter chair rail band near the bottom."""
    h = w = 256
    bw = 32
    img = np.zeros((h, w, 3))
    grain = smooth_noise(rng, h, w, 32)
    walnut = np.array([0.42, 0.28, 0.18])
    xx = np.arange(w)
    for b in range(w // bw):
        cols = slice(b * bw, (b + 1) * bw)
        tone = 0.85 + 0.3 * rng.random()
        streak = 0.5 + 0.5 * np.sin((xx[cols][None, :] * 1.1 + 5 * grain[:, cols] + 10 * rng.random()))
        img[:, cols] = walnut * tone * (0.85 + 0.15 * streak[..., None])
    img[:, ::bw] *= 0.45
    img[200:212] = np.array([0.70, 0.55, 0.36])
    img[199] *= 0.5
    img[212] *= 0.5
    return to_img(img)


def chair_wood(rng):
    """A pale, nearly white wood grain (the object colour multiplies it)."""
    h = w = 128
    grain = smooth_noise(rng, h, w, 16)
    yy = np.arange(h)[:, None]
    streak = 0.5 + 0.5 * np.sin(yy * 0.6 + 8 * grain)
    v = 0.82 + 0.18 * streak
    return to_img(np.repeat(v[..., None], 3, axis=2))


# ---------------------------------------------------------------------------------------------
# Scene file and layout checks.


def footprint(mesh, pos, yaw, scale):
    """Floor corners of a builtin mesh placed like the loader places it."""
    hx, hy = {"builtin:table": (0.4, 0.3), "builtin:box": (0.5, 0.5)}[mesh]
    hx, hy = hx * scale[0], hy * scale[1]
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    return [(pos[0] + c * x - s * y, pos[1] + s * x + c * y) for x in (-hx, hx) for y in (-hy, hy)]


def point_to_polygon(p, corners):
    """Distance from p to a rectangle given by its 4 corners in footprint() order
    ((-,-), (-,+), (+,-), (+,+)); 0 inside."""
    q = [np.array(corners[i], float) for i in (0, 1, 3, 2)]  # around the rectangle
    p = np.array(p, float)
    best, signs = float("inf"), []
    for i in range(4):
        a, b = q[i], q[(i + 1) % 4]
        ab, ap = b - a, p - a
        t = max(0.0, min(1.0, float(ap @ ab) / float(ab @ ab)))
        best = min(best, float(np.linalg.norm(ap - t * ab)))
        signs.append(ab[0] * ap[1] - ab[1] * ap[0])
    if all(s >= 0 for s in signs) or all(s <= 0 for s in signs):
        return 0.0
    return best


def check_layout(goal, chair_fp):
    gx, gy, _ = goal
    ok = True

    def need(cond, msg):
        nonlocal ok
        print(("ok   " if cond else "FAIL ") + msg)
        ok &= cond

    reach = START_RADIUS + BODY_HALF
    need(ROOM_MIN[0] + 0.1 <= gx - reach and gx + reach <= ROOM_MAX[0] - 0.1
         and ROOM_MIN[1] + 0.1 <= gy - reach and gy + reach <= ROOM_MAX[1] - 0.1,
         f"start region (goal +- {reach:.1f} m) inside the room")
    walls = lambda pts: min(min(x - ROOM_MIN[0], ROOM_MAX[0] - x, y - ROOM_MIN[1], ROOM_MAX[1] - y) for x, y in pts)
    need(walls(chair_fp) >= WALL_MARGIN, f"chair {walls(chair_fp):.2f} m inside the walls")
    chair_box = [(min(p[0] for p in chair_fp), min(p[1] for p in chair_fp)), (min(p[0] for p in chair_fp), max(p[1] for p in chair_fp)),
                 (max(p[0] for p in chair_fp), min(p[1] for p in chair_fp)), (max(p[0] for p in chair_fp), max(p[1] for p in chair_fp))]
    for mesh, pos, yaw, scale, _ in DISTRACTORS:
        fp = footprint(mesh, pos, yaw, scale)
        dg = point_to_polygon((gx, gy), fp)
        dc = min(min(point_to_polygon(c, fp) for c in chair_box), min(point_to_polygon(c, chair_box) for c in fp))
        need(dg >= reach, f"{mesh} at {pos}: {dg:.2f} m from the goal (>= {reach:.1f})")
        need(dc >= 1.3, f"{mesh} at {pos}: {dc:.2f} m from the chair (>= 1.3)")
        need(walls(fp) >= WALL_MARGIN, f"{mesh} at {pos}: {walls(fp):.2f} m inside the walls")
    return ok


def chair_footprint(m):
    """The chair's floor footprint corners as the loader places it (bbox-centred, turned)."""
    v = np.array(m.v)
    lo, hi = v[:, :2].min(0), v[:, :2].max(0)
    hx, hy = (hi - lo) / 2
    c, s = math.cos(math.radians(CHAIR_YAW)), math.sin(math.radians(CHAIR_YAW))
    return [(CHAIR_POS[0] + c * x - s * y, CHAIR_POS[1] + s * x + c * y) for x in (-hx, hx) for y in (-hy, hy)]


def write_scene(goal):
    fmt = lambda a: "[" + ", ".join(f"{x:g}" for x in a) + "]"
    obj = lambda mesh, pos, yaw, scale, color: (
        f'{{"mesh": "{mesh}", "position": {fmt(pos)}, "yaw_deg": {yaw:g}, '
        + (f'"scale": {fmt(scale)}, ' if tuple(scale) != (1.0, 1.0, 1.0) else "")
        + f'"color": {fmt(color)}}}')
    text = f"""{{
  "prompt": "chair",
  "room": {{
    "min": {fmt(ROOM_MIN)},
    "max": {fmt(ROOM_MAX)},
    "height": {ROOM_HEIGHT:g},
    "floor_texture": "floor_planks.jpg",
    "floor_tile_m": 1.2,
    "wall_textures": ["wall_brick.jpg", "wall_stripes.jpg", "wall_poster.jpg", "wall_panels.jpg"],
    "wall_tile_m": 1.4,
    "floor_color": [255, 250, 240],
    "wall_color": [250, 248, 242],
    "ceiling_color": [242, 244, 248]
  }},
  "camera": {{
    "width": 480, "height": 640,
    "fx": 240.0, "fy": 240.0, "cx": 240.0, "cy": 320.0,
    "mount_height": 0.6, "pitch_deg": -15.0, "near": 0.05
  }},
  "light": {{"direction": [-0.5, 0.6, 1.0], "ambient": 0.5, "diffuse": 0.5}},
  "goal": {{"x": {goal[0]:.4f}, "y": {goal[1]:.4f}, "yaw_deg": {goal[2]:.4f}}},
  "target": {{"mesh": "chair.obj", "position": {fmt(CHAIR_POS)}, "yaw_deg": {CHAIR_YAW:g}, "color": [175, 60, 45], "texture": "chair_wood.jpg"}},
  "distractors": [
""" + ",\n".join("    " + obj(*d) for d in DISTRACTORS) + "\n  ]\n}\n"
    json.loads(text)  # well-formed
    with open(os.path.join(OUT, "scene.json"), "w") as fh:
        fh.write(text)


def main():
    os.makedirs(OUT, exist_ok=True)
    chair = make_chair()
    assert chair.triangles() < 400, chair.triangles()
    chair.write_obj(os.path.join(OUT, "chair.obj"))
    v = np.array(chair.v)
    print(f"chair.obj: {len(chair.v)} vertices, {chair.triangles()} triangles, "
          f"extent x {v[:, 0].min():.3f}..{v[:, 0].max():.3f} y {v[:, 1].min():.3f}..{v[:, 1].max():.3f} "
          f"z {v[:, 2].min():.3f}..{v[:, 2].max():.3f} (world-style: x front, z up)")

    textures = [("floor_planks.jpg", floor_planks, 1), ("wall_brick.jpg", wall_brick, 2), ("wall_stripes.jpg", wall_stripes, 3),
                ("wall_poster.jpg", wall_poster, 4), ("wall_panels.jpg", wall_panels, 5), ("chair_wood.jpg", chair_wood, 6)]
    for name, fn, seed in textures:
        size = save_jpeg(fn(np.random.default_rng(seed)), name)
        print(f"{name}: {size} bytes")

    goal = goal_pose()
    print(f"goal: x {goal[0]:.4f} y {goal[1]:.4f} yaw_deg {goal[2]:.4f}")
    ok = check_layout(goal, chair_footprint(chair))
    write_scene(goal)
    if not ok:
        sys.exit("layout check failed")


if __name__ == "__main__":
    main()
