"""Pinhole camera image of a flat synthetic town by ray casting: textured ground, boxes, sky.

Frames and units (metres, radians):
- global frame: x east, y north, z up; the ground is the plane z = 0;
- camera frame: x right, y down, z forward (nuScenes' cameras); ``cam_to_world`` (4, 4) maps camera
  points to global ones, its rotation R orthonormal, its last row (0, 0, 0, 1);
- ``intrinsic`` K: the 3 x 3 pinhole matrix at the rendered size, last row (0, 0, 1);
- box frame: origin at the box centre, x along the yaw (the length, nuScenes' wlh[1]), y to its
  left (the width, wlh[0]), z up (the height, wlh[2]); yaw CCW from global +x, about z only.

Pixels: pixel (row i, column j) is the ray through the image point (u, v) = (j + 0.5, i + 0.5), so
pixel j spans u in [j, j + 1), the convention of the devkit's ``view_points`` (a point lands in
pixel (floor(v), floor(u))). Its direction is d = R K^-1 [u, v, 1], not normalized: with K's last
row (0, 0, 1) a hit at ray parameter t lies at camera-frame depth z = t, at ray length t |d|.

Visibility is a depth buffer over the boxes and the ground: the nearest hit with t > 0 wins; a box
replaces the current nearest only when strictly nearer (so on an exact tie the lower box index
wins over a higher one, and the ground over a box). Every hit whose ray length exceeds
``max_distance`` is dropped, boxes as well as the ground (beyond it everything is sky).
- Boxes: exact ray / oriented-box intersection by slabs in the box frame (`ray_box_entry`); only
  entering hits count (t_enter > 0), so a box holding the camera is invisible. The face is the axis
  whose slab is entered last (x, y, z in that order on an exact tie at an edge) and its colour
  ``floor(base * FACE_SHADES[face] + 0.5)`` per channel (`shaded_colours`): top 1.0, the two end
  faces (normal +-box x) 0.8, the two side faces (normal +-box y) 0.6, bottom 0.45.
- Ground: a ray with d_z < 0 meets z = 0 at t = -origin_z / d_z; texel (r, c) covers global
  x in [x0 + c res, x0 + (c + 1) res), y in [y0 + r res, y0 + (r + 1) res) (rows grow with +y),
  found by floor; outside the texture the class is 0. Its colour is ``ground_palette[class]``
  exactly (no shading: painted lines keep their colours).
- Sky: every ray that hits nothing: ``floor(SKY_HORIZON + (SKY_ZENITH - SKY_HORIZON) s + 0.5)``
  per channel, s = max(d_z, 0) / |d| the sine of the ray's elevation (horizon colour at and below
  the horizon, zenith colour straight up).

Speed: boxes are culled once per call (`cull_boxes`, exactly: a culled box could have no visible
hit) and each kept box is tested only over the pixels of its screen rectangle; rows run in
parallel (``numba.prange``, in a permuted order that gives every thread rows all over the image),
each independently of the others, so the output does not depend on the number of threads:
identical inputs give identical bytes.
"""

from __future__ import annotations

import math
from numbers import Integral

import numpy as np
from numba import njit, prange

from riskprep.raster.grid import clip_cells

FACE_TOP, FACE_END, FACE_SIDE, FACE_BOTTOM = 0, 1, 2, 3
FACE_SHADES = (1.0, 0.8, 0.6, 0.45)  # indexed by the FACE_* codes above
SKY_HORIZON = (200, 218, 235)  # RGB at elevation <= 0
SKY_ZENITH = (70, 120, 200)  # RGB straight up


def shaded_colours(base: np.ndarray) -> np.ndarray:
    """(4, 3) uint8: the colours of a box of base RGB ``base`` (3,) uint8 on its faces, rows in
    FACE_* order (top, end, side, bottom): ``floor(base * FACE_SHADES[face] + 0.5)``."""
    base = np.asarray(base)
    if base.shape != (3,) or base.dtype != np.uint8:
        raise ValueError(f"shaded_colours: base must be (3,) uint8, got {base.shape} {base.dtype}")
    return _shade_table(base[None])[0]


def _shade_table(colours: np.ndarray) -> np.ndarray:
    """(M, 4, 3) uint8 face colours of (M, 3) uint8 base colours."""
    shades = np.asarray(FACE_SHADES, dtype=np.float64)[None, :, None]
    return np.floor(colours.astype(np.float64)[:, None, :] * shades + 0.5).astype(np.uint8)


@njit(cache=True, inline="always")
def _slab(o: float, d: float, h: float) -> tuple[float, float]:
    """Entry and exit parameters of the ray o + t d (one box axis) in the slab [-h, h]:
    (-inf, inf) for a parallel ray inside the slab, (inf, -inf) for one outside it."""
    if d == 0.0:
        if abs(o) > h:
            return math.inf, -math.inf
        return -math.inf, math.inf
    ta = (-h - o) / d
    tb = (h - o) / d
    if ta < tb:
        return ta, tb
    return tb, ta


@njit(cache=True, inline="always")
def ray_box_entry(
    ox: float,
    oy: float,
    oz: float,
    dx: float,
    dy: float,
    dz: float,
    hx: float,
    hy: float,
    hz: float,
) -> tuple[float, int]:
    """Entering hit of the ray o + t d (box frame) with the box |x| <= hx, |y| <= hy, |z| <= hz.

    Returns (t_enter, face) with face a FACE_* code (the axis entered last, x before y before z on
    a tie); (inf, -1) when the ray misses the box or enters it at t <= 0 (o inside or behind).
    """
    n0, f0 = _slab(ox, dx, hx)
    n1, f1 = _slab(oy, dy, hy)
    n2, f2 = _slab(oz, dz, hz)
    t_enter, face = n0, FACE_END
    if n1 > t_enter:
        t_enter, face = n1, FACE_SIDE
    if n2 > t_enter:
        t_enter, face = n2, (FACE_TOP if dz < 0.0 else FACE_BOTTOM)
    if t_enter > min(f0, f1, f2) or not t_enter > 0.0:
        return math.inf, -1
    return t_enter, face


@njit(cache=True)
def _coprime_stride(n: int) -> int:
    """The first integer >= 0.618 n that is coprime with n: ``r -> (r * stride) % n`` permutes
    range(n) and spreads any run of consecutive r over the whole range."""
    s = max(int(0.618 * n), 1)
    while True:
        a, b = s, n
        while b:
            a, b = b, a % b
        if a == 1:
            return s
        s += 1


@njit(cache=True)
def cull_boxes(
    k: np.ndarray,
    m: np.ndarray,
    rot: np.ndarray,
    origin: np.ndarray,
    width: int,
    height: int,
    centres: np.ndarray,
    sizes: np.ndarray,
    yaws: np.ndarray,
    max_distance: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The boxes that may be visible, with what the pixel loop needs of each.

    Args:
        k: (3, 3) intrinsic; m: (3, 3) R K^-1 (pixel (u, v, 1) -> global ray direction);
        rot, origin: rotation (3, 3) and position (3,) of the camera (cam_to_world).
        centres, sizes (wlh), yaws: the boxes as in `render_view`.
    A box is dropped when its size or pose is not finite and > 0, when the camera lies in the closed
    box, when its nearest point is farther than ``max_distance`` or when all its corners have
    camera depth <= 0: none of these can have a counted hit. Returns, per kept box q:
    ``index[q]`` (its row in the inputs), ``rect[q]`` = (row0, row1, col0, col1) the pixels to test
    (half-open; the pixel centres inside the bounding rectangle of the projected corners, with one
    pixel of margin; the whole image when the box straddles the camera plane z = 0),
    ``frame[q]`` (3, 4): columns 0-2 map (u, v, 1) to the ray direction in the box frame, column 3
    is the camera position in the box frame, ``half[q]`` the half sizes along box x, y, z.
    """
    n_box = centres.shape[0]
    index = np.empty(n_box, dtype=np.int64)
    rect = np.empty((n_box, 4), dtype=np.int64)
    frame = np.empty((n_box, 3, 4), dtype=np.float64)
    half = np.empty((n_box, 3), dtype=np.float64)
    corner = np.empty(3, dtype=np.float64)
    kept = 0
    for n in range(n_box):
        hx, hy, hz = 0.5 * sizes[n, 1], 0.5 * sizes[n, 0], 0.5 * sizes[n, 2]
        ok = math.isfinite(yaws[n])
        for a in range(3):
            ok = ok and math.isfinite(centres[n, a]) and 0.0 < sizes[n, a] < math.inf
        if not ok:
            continue
        c, s = math.cos(yaws[n]), math.sin(yaws[n])
        rx, ry, rz = origin[0] - centres[n, 0], origin[1] - centres[n, 1], origin[2] - centres[n, 2]
        ox, oy, oz = rx * c + ry * s, -rx * s + ry * c, rz
        ex, ey, ez = max(abs(ox) - hx, 0.0), max(abs(oy) - hy, 0.0), max(abs(oz) - hz, 0.0)
        if (ex == 0.0 and ey == 0.0 and ez == 0.0) or math.sqrt(
            ex * ex + ey * ey + ez * ez
        ) > max_distance:
            continue
        u0, u1, v0, v1 = math.inf, -math.inf, math.inf, -math.inf
        n_front = 0
        for q in range(8):
            bx = hx if q & 1 else -hx
            by = hy if q & 2 else -hy
            bz = hz if q & 4 else -hz
            corner[0] = centres[n, 0] + bx * c - by * s - origin[0]
            corner[1] = centres[n, 1] + bx * s + by * c - origin[1]
            corner[2] = centres[n, 2] + bz - origin[2]
            # camera frame: rot^T (p - origin)
            px = rot[0, 0] * corner[0] + rot[1, 0] * corner[1] + rot[2, 0] * corner[2]
            py = rot[0, 1] * corner[0] + rot[1, 1] * corner[1] + rot[2, 1] * corner[2]
            pz = rot[0, 2] * corner[0] + rot[1, 2] * corner[1] + rot[2, 2] * corner[2]
            if pz > 0.0:
                n_front += 1
                u = (k[0, 0] * px + k[0, 1] * py + k[0, 2] * pz) / pz
                v = (k[1, 0] * px + k[1, 1] * py + k[1, 2] * pz) / pz
                u0, u1, v0, v1 = min(u0, u), max(u1, u), min(v0, v), max(v1, v)
        if n_front == 0:
            continue
        if n_front == 8:
            # pixel j is tested when its centre j + 0.5 may lie in [u0, u1] (one pixel of margin)
            c0 = max(int(math.floor(clip_cells(u0 - 0.5, width))) - 1, 0)
            c1 = min(int(math.floor(clip_cells(u1 - 0.5, width))) + 2, width)
            r0 = max(int(math.floor(clip_cells(v0 - 0.5, height))) - 1, 0)
            r1 = min(int(math.floor(clip_cells(v1 - 0.5, height))) + 2, height)
            if c0 >= c1 or r0 >= r1:
                continue
        else:
            r0, r1, c0, c1 = 0, height, 0, width
        index[kept] = n
        rect[kept, 0], rect[kept, 1], rect[kept, 2], rect[kept, 3] = r0, r1, c0, c1
        for b in range(3):  # box-frame direction: Rz(-yaw) m
            frame[kept, 0, b] = c * m[0, b] + s * m[1, b]
            frame[kept, 1, b] = -s * m[0, b] + c * m[1, b]
            frame[kept, 2, b] = m[2, b]
        frame[kept, 0, 3], frame[kept, 1, 3], frame[kept, 2, 3] = ox, oy, oz
        half[kept, 0], half[kept, 1], half[kept, 2] = hx, hy, hz
        kept += 1
    return index[:kept], rect[:kept], frame[:kept], half[:kept]


@njit(cache=True, parallel=True)
def render_kernel(
    k: np.ndarray,
    m: np.ndarray,
    rot: np.ndarray,
    origin: np.ndarray,
    width: int,
    height: int,
    texture: np.ndarray,
    x0: float,
    y0: float,
    res: float,
    palette: np.ndarray,
    centres: np.ndarray,
    sizes: np.ndarray,
    yaws: np.ndarray,
    face_colours: np.ndarray,
    max_distance: float,
    sky_horizon: np.ndarray,
    sky_zenith: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`render_view` on validated arrays (the rules are the module docstring's).

    Args:
        k, m, rot, origin: as in `cull_boxes`; texture (Ht, Wt) uint8 with every value a row of
            palette (n, 3) uint8; face_colours: (M, 4, 3) uint8 colour of each box face
            (`shaded_colours`); sky_horizon, sky_zenith: (3,) float64 RGB.
    """
    index, rect, frame, half = cull_boxes(
        k, m, rot, origin, width, height, centres, sizes, yaws, max_distance
    )
    n_cand = index.shape[0]
    th, tw = texture.shape
    ox, oy, oz = origin[0], origin[1], origin[2]
    rgb = np.empty((height, width, 3), dtype=np.uint8)
    depth = np.empty((height, width), dtype=np.float32)
    ids = np.empty((height, width), dtype=np.int32)
    # nearest t so far, in float64 (not the float32 output); one array for all rows, as numba
    # hoists a per-row np.empty out of the prange loop
    nearest = np.empty((height, width), dtype=np.float64)
    stride = _coprime_stride(height)
    for r in prange(height):
        i = (r * stride) % height  # rows of a thread's chunk spread over the image (sky is cheap)
        v = i + 0.5
        ax = m[0, 1] * v + m[0, 2]
        ay = m[1, 1] * v + m[1, 2]
        az = m[2, 1] * v + m[2, 2]
        for j in range(width):
            u = j + 0.5
            dx, dy, dz = m[0, 0] * u + ax, m[1, 0] * u + ay, m[2, 0] * u + az
            nd = math.sqrt(dx * dx + dy * dy + dz * dz)
            ids[i, j] = -1
            t = math.inf
            if dz < 0.0:
                tg = -oz / dz
                if tg > 0.0 and tg * nd <= max_distance:
                    t = tg
                    cls = 0
                    fc = (ox + tg * dx - x0) / res
                    fr = (oy + tg * dy - y0) / res
                    if 0.0 <= fc < tw and 0.0 <= fr < th:
                        cls = texture[int(fr), int(fc)]
                    rgb[i, j, 0] = palette[cls, 0]
                    rgb[i, j, 1] = palette[cls, 1]
                    rgb[i, j, 2] = palette[cls, 2]
            if t == math.inf:
                s = max(dz, 0.0) / nd
                for ch in range(3):
                    sky = sky_horizon[ch] + (sky_zenith[ch] - sky_horizon[ch]) * s
                    rgb[i, j, ch] = np.uint8(math.floor(sky + 0.5))
            nearest[i, j] = t
        for q in range(n_cand):
            if not (rect[q, 0] <= i < rect[q, 1]):
                continue
            bx = frame[q, 0, 1] * v + frame[q, 0, 2]
            by = frame[q, 1, 1] * v + frame[q, 1, 2]
            bz = frame[q, 2, 1] * v + frame[q, 2, 2]
            n = index[q]
            for j in range(rect[q, 2], rect[q, 3]):
                u = j + 0.5
                ex, ey, ez = (
                    frame[q, 0, 0] * u + bx,
                    frame[q, 1, 0] * u + by,
                    frame[q, 2, 0] * u + bz,
                )
                t, face = ray_box_entry(
                    frame[q, 0, 3],
                    frame[q, 1, 3],
                    frame[q, 2, 3],
                    ex,
                    ey,
                    ez,
                    half[q, 0],
                    half[q, 1],
                    half[q, 2],
                )
                # |d| is the same in the box frame (a rotation of the global one)
                if t < nearest[i, j] and t * math.sqrt(ex * ex + ey * ey + ez * ez) <= max_distance:
                    nearest[i, j] = t
                    ids[i, j] = n
                    rgb[i, j, 0] = face_colours[n, face, 0]
                    rgb[i, j, 1] = face_colours[n, face, 1]
                    rgb[i, j, 2] = face_colours[n, face, 2]
        for j in range(width):
            depth[i, j] = nearest[i, j]
    return rgb, depth, ids


def _floats(name: str, a: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``a`` as a C-contiguous float64 array of ``shape`` (None: any length), all finite."""
    arr = np.asarray(a)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"render_view: {name} must be a real number array, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(
        n is not None and n != s for n, s in zip(shape, arr.shape, strict=True)
    ):
        want = "(" + ", ".join("N" if n is None else str(n) for n in shape) + ")"
        raise ValueError(f"render_view: {name} must have shape {want}, got {arr.shape}")
    arr = np.array(arr, dtype=np.float64, order="C")  # a copy: keeps 0-d arrays 0-d
    if not np.isfinite(arr).all():
        raise ValueError(f"render_view: {name} must be finite")
    return arr


def _bytes(name: str, a: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``a`` as a C-contiguous uint8 array of ``shape`` (None: any length)."""
    arr = np.asarray(a)
    if arr.dtype != np.uint8:
        raise ValueError(f"render_view: {name} must be uint8, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(
        n is not None and n != s for n, s in zip(shape, arr.shape, strict=True)
    ):
        want = "(" + ", ".join("N" if n is None else str(n) for n in shape) + ")"
        raise ValueError(f"render_view: {name} must have shape {want}, got {arr.shape}")
    return np.ascontiguousarray(arr)


def render_view(
    intrinsic: np.ndarray,
    cam_to_world: np.ndarray,
    width: int,
    height: int,
    texture: np.ndarray,
    tex_origin: tuple[float, float],
    tex_res: float,
    ground_palette: np.ndarray,
    centres: np.ndarray,
    sizes: np.ndarray,
    yaws: np.ndarray,
    colours: np.ndarray,
    max_distance: float = 250.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one pinhole camera image of the ground texture and the boxes (module docstring).

    Args:
        intrinsic: (3, 3) pinhole K at the rendered size, finite, invertible, last row (0, 0, 1).
        cam_to_world: (4, 4) camera frame (x right, y down, z forward) -> global (x east, y north,
            z up), metres; orthonormal rotation (det +1), last row (0, 0, 0, 1).
        width, height: image size in pixels, >= 1.
        texture: (Ht, Wt) uint8 ground class codes, texel (r, c) covering global
            x in [x0 + c res, x0 + (c + 1) res), y in [y0 + r res, y0 + (r + 1) res).
        tex_origin: (x0, y0), metres; tex_res: metres per texel, > 0.
        ground_palette: (n_classes, 3) uint8 RGB per class (class 0 outside the texture); every
            texture value must be < n_classes.
        centres: (M, 3) box centres, global; sizes: (M, 3) nuScenes wlh (width along box y,
            length along box x, height along z), > 0; yaws: (M,) rad CCW from global +x;
        colours: (M, 3) uint8 base RGB of each box (its face colours: `shaded_colours`).
        max_distance: hits with a longer ray (metres from the camera) are sky; > 0, may be inf.

    Returns:
        rgb (height, width, 3) uint8; depth (height, width) float32, the camera-frame z of the
        visible surface (inf for sky); ids (height, width) int32, the index of the visible box,
        -1 for ground and sky.

    Raises:
        ValueError: naming the first argument that breaks these rules.
    """
    k = _floats("intrinsic", intrinsic, (3, 3))
    if not np.array_equal(k[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"render_view: intrinsic's last row must be (0, 0, 1), got {k[2]}")
    if abs(np.linalg.det(k)) < 1e-12:
        raise ValueError("render_view: intrinsic must be invertible")
    pose = _floats("cam_to_world", cam_to_world, (4, 4))
    if not np.array_equal(pose[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(
            f"render_view: cam_to_world's last row must be (0, 0, 0, 1), got {pose[3]}"
        )
    rot = np.ascontiguousarray(pose[:3, :3])
    if not np.allclose(rot.T @ rot, np.eye(3), rtol=0.0, atol=1e-6) or np.linalg.det(rot) < 0:
        raise ValueError("render_view: cam_to_world's rotation must be orthonormal with det +1")
    for name, n in (("width", width), ("height", height)):
        if isinstance(n, bool) or not isinstance(n, Integral) or n < 1:
            raise ValueError(f"render_view: {name} must be an integer >= 1, got {n!r}")
    tex = _bytes("texture", texture, (None, None))
    x0, y0 = _floats("tex_origin", tex_origin, (2,))
    res = float(_floats("tex_res", tex_res, ()))
    if not res > 0.0:
        raise ValueError(f"render_view: tex_res must be > 0, got {res}")
    palette = _bytes("ground_palette", ground_palette, (None, 3))
    if palette.shape[0] < 1:
        raise ValueError("render_view: ground_palette must have at least one class (class 0)")
    if tex.size and int(tex.max()) >= palette.shape[0]:
        raise ValueError(
            f"render_view: texture holds class {int(tex.max())} but ground_palette has only "
            f"{palette.shape[0]} classes"
        )
    cen = _floats("centres", centres, (None, 3))
    n_box = cen.shape[0]
    siz = _floats("sizes", sizes, (n_box, 3))
    if not (siz > 0.0).all():
        raise ValueError("render_view: sizes must be > 0")
    yaw = _floats("yaws", yaws, (n_box,))
    face_colours = _shade_table(_bytes("colours", colours, (n_box, 3)))
    max_d = np.asarray(max_distance)
    if max_d.shape != () or max_d.dtype.kind not in "fiu" or not float(max_d) > 0.0:
        raise ValueError(f"render_view: max_distance must be a number > 0, got {max_distance!r}")
    m = np.ascontiguousarray(rot @ np.linalg.inv(k))
    return render_kernel(
        k,
        m,
        rot,
        np.ascontiguousarray(pose[:3, 3]),
        int(width),
        int(height),
        tex,
        float(x0),
        float(y0),
        res,
        palette,
        cen,
        siz,
        yaw,
        face_colours,
        float(max_d),
        np.asarray(SKY_HORIZON, dtype=np.float64),
        np.asarray(SKY_ZENITH, dtype=np.float64),
    )
