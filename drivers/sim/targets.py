"""Calibration targets seen by the simulated laser head's *true* camera.

What the sensor calibration (in ``cellctl.vision.sensor_calibration``) is tested against:

- :func:`render_chessboard`: a printed chessboard on a flat plate, lit by ambient light (laser
  off). Each pixel's board coordinates come from undistorting every pixel centre with the
  true lens (``cv2.undistortPoints``) and meeting the board plane; edges are anti-aliased by a
  box filter of the pixel's footprint on the board.
- :func:`render_plate_stripe`: the laser stripe (ambient off) on that same flat plate.
- :func:`render_sphere_stripe`: the laser stripe on a reference sphere.
- :func:`plate_poses`, :func:`chessboard_views`: target poses for the calibrations.

Frames (mm): *board* (origin at the first inner corner, x along the rows of inner corners, y
along the columns, z = 0 the printed face, +z out of the face towards the camera side is -z of
OpenCV's board convention; see :func:`board_corners`), *sensor* and *camera* as in
:mod:`drivers.sim.camera` (``p_cam = R_cs p_s + t_cs``). Photometry and noise follow
:class:`drivers.sim.camera.RenderSettings`. Pixel convention: row r covers [r - 0.5, r + 0.5].
Never imports ``cellctl``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from drivers.sim.camera import RenderSettings, SensorTruth
from drivers.sim.gantry_truth import FloatArray

Image = NDArray[np.uint8] | NDArray[np.uint16]


@dataclass(frozen=True)
class Chessboard:
    """A printed chessboard: ``inner`` = (columns, rows) of inner corners, square side (mm)."""

    inner: tuple[int, int] = (9, 7)
    square_mm: float = 6.0

    def corners(self) -> FloatArray:
        """Inner corners (N, 3) in the board frame (mm, z = 0), row-major (x fastest), the
        order ``cv2.findChessboardCorners`` reports for an unrotated view."""
        nx, ny = self.inner
        gx, gy = np.meshgrid(np.arange(nx), np.arange(ny))
        out: FloatArray = (
            np.column_stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)]).astype(np.float64)
            * self.square_mm
        )
        return out

    @property
    def centre_mm(self) -> FloatArray:
        nx, ny = self.inner
        return np.array([(nx - 1) / 2.0, (ny - 1) / 2.0, 0.0]) * self.square_mm


@dataclass(frozen=True, eq=False)
class BoardPose:
    """Board -> camera transform (``p_cam = R p_board + t``, mm)."""

    rotation: Rotation
    translation_mm: FloatArray

    def plane(self) -> tuple[FloatArray, float]:
        """The board face in the camera frame: unit normal n and d with n . p = d."""
        n = self.rotation.apply(np.array([0.0, 0.0, 1.0]))
        return n, float(n @ self.translation_mm)


def _noise(
    img: NDArray[np.float32], settings: RenderSettings, rng: np.random.Generator, bit_depth: int
) -> Image:
    scale = 257.0 if bit_depth == 16 else 1.0
    full = 65535.0 if bit_depth == 16 else 255.0
    img = img * np.float32(scale)
    var = np.maximum(img, 0.0) * np.float32(settings.conversion_gain_dn_per_e * scale) + np.float32(
        (settings.read_noise_dn * scale) ** 2
    )
    img = img + np.sqrt(var) * rng.standard_normal(img.shape, dtype=np.float32)
    np.clip(img, 0.0, full, out=img)
    if bit_depth == 16:
        return np.rint(img).astype(np.uint16)
    return np.rint(img).astype(np.uint8)


def render_chessboard(
    sensor: SensorTruth,
    board: Chessboard,
    pose: BoardPose,
    rng: np.random.Generator,
    *,
    width: int = 1280,
    height: int = 1024,
    dark_dn: float = 30.0,
    light_dn: float = 200.0,
    bit_depth: int = 8,
    settings: RenderSettings | None = None,
) -> Image:
    """A frame of ``board`` at ``pose`` through the true optics of ``sensor`` (laser off).

    The board has a white margin of one square around the squares; beyond it the plate is
    mid-grey. Anti-aliasing: each pixel's value is the box-filtered checker pattern over the
    pixel's footprint on the board (from the local derivatives of the board coordinates)."""
    st = settings or RenderSettings()
    xy = _undistorted_grid(sensor, width, height)
    # ray (x, y, 1) meets the board plane; board coordinates by the inverse rigid transform
    r = pose.rotation.as_matrix()
    n, d = pose.plane()
    ray = np.concatenate([xy, np.ones((height, width, 1))], axis=2)
    t = d / (ray @ n)
    p_cam = ray * t[..., None]
    p_board = (p_cam - pose.translation_mm) @ r  # R^T (p - t)
    bx, by = p_board[..., 0] / board.square_mm, p_board[..., 1] / board.square_mm
    # footprint of one pixel in squares (half-width of the box filter)
    fx = 0.5 * (np.abs(np.gradient(bx, axis=1)) + np.abs(np.gradient(bx, axis=0)))
    fy = 0.5 * (np.abs(np.gradient(by, axis=1)) + np.abs(np.gradient(by, axis=0)))

    def edge(c: FloatArray, f: FloatArray) -> FloatArray:
        # signed distance (squares) to the nearest grid line, positive in even squares
        frac = np.mod(c, 2.0)
        dist_line = np.minimum.reduce([frac, np.abs(1.0 - frac), 2.0 - frac])
        sign = np.where(frac < 1.0, 1.0, -1.0)
        out: FloatArray = np.clip(sign * dist_line / np.maximum(f, 1e-6), -1.0, 1.0)
        return out

    # squares lie in [-1, nx] x [-1, ny] (inner corners at the integers 0..nx-1); the same box
    # filter blends the squares into the white margin and the margin into the grey plate
    nx, ny = board.inner
    checker = edge(bx + 1.0, fx) * edge(by + 1.0, fy)  # +1: the corner square is dark
    value = 0.5 * (light_dn + dark_dn) - 0.5 * (light_dn - dark_dn) * checker

    m_sq = _inside_box(bx, by, fx, fy, (-1.0, nx), (-1.0, ny))
    m_mg = _inside_box(bx, by, fx, fy, (-2.0, nx + 1.0), (-2.0, ny + 1.0))
    img = m_sq * value + (1.0 - m_sq) * (m_mg * light_dn + (1.0 - m_mg) * 0.5 * light_dn)
    img = np.where(t > 0, img, 0.0)
    return _noise(img.astype(np.float32), st, rng, bit_depth)


_GRID_CACHE: dict[tuple[int, int, int], tuple[SensorTruth, FloatArray]] = {}


def _undistorted_grid(sensor: SensorTruth, width: int, height: int) -> FloatArray:
    """Undistorted normalized coordinates (H, W, 2) of every pixel centre under the true lens
    (cached per sensor: undistorting 1.3 M points takes ~0.3 s)."""
    key = (id(sensor), width, height)
    hit = _GRID_CACHE.get(key)
    if hit is not None and hit[0] is sensor:
        return hit[1]
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.column_stack([uu.ravel(), vv.ravel()]).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    xy: FloatArray = np.asarray(
        cv2.undistortPoints(pix, sensor.camera_matrix, sensor.dist_coeffs, None, None, None, crit),
        dtype=np.float64,
    ).reshape(height, width, 2)
    if len(_GRID_CACHE) > 8:
        _GRID_CACHE.clear()
    _GRID_CACHE[key] = (sensor, xy)
    return xy


def _inside_box(
    bx: FloatArray,
    by: FloatArray,
    fx: FloatArray,
    fy: FloatArray,
    xr: tuple[float, float],
    yr: tuple[float, float],
) -> FloatArray:
    """Box-filtered indicator (0..1) of the rectangle xr x yr (board squares)."""
    dx = np.minimum(bx - xr[0], xr[1] - bx) / np.maximum(fx, 1e-6)
    dy = np.minimum(by - yr[0], yr[1] - by) / np.maximum(fy, 1e-6)
    out: FloatArray = (0.5 + 0.5 * np.clip(dx, -1, 1)) * (0.5 + 0.5 * np.clip(dy, -1, 1))
    return out


def laser_plane_camera(sensor: SensorTruth) -> tuple[FloatArray, float]:
    """The true laser sheet in the camera frame: unit normal n and d with n . p = d (mm)."""
    r = sensor.camera_rotation
    n = r.apply(sensor.laser_normal)
    p = sensor.to_camera(sensor.laser_point_mm)[0]
    return n, float(n @ p)


def _draw_stripe(
    sensor: SensorTruth,
    pts_cam: FloatArray,
    width: int,
    height: int,
    rng: np.random.Generator,
    settings: RenderSettings,
    bit_depth: int,
    noise: bool,
) -> tuple[Image, FloatArray]:
    """Draw the stripe through camera-frame points ``pts_cam`` (M, 3), ordered along the
    stripe; returns the image and the true centre row per column (NaN: none)."""
    st = settings
    centre = np.full(width, np.nan)
    if pts_cam.shape[0] >= 2:
        uv = cv2.projectPoints(
            np.ascontiguousarray(pts_cam.reshape(-1, 1, 3)),
            np.zeros(3),
            np.zeros(3),
            sensor.camera_matrix,
            sensor.dist_coeffs,
        )[0]
        uv = uv.reshape(-1, 2)
        if uv[-1, 0] < uv[0, 0]:
            uv = uv[::-1]
        mono = np.all(np.diff(uv[:, 0]) > 0)
        if mono:
            cols = np.arange(width, dtype=float)
            inside = (cols >= uv[0, 0]) & (cols <= uv[-1, 0])
            v = np.interp(cols, uv[:, 0], uv[:, 1])
            centre = np.where(inside & (v > 6) & (v < height - 7), v, np.nan)
    has = np.isfinite(centre)
    cols_f = np.arange(width, dtype=np.float32)
    img = np.broadcast_to(
        (st.background_dn * (1.0 + st.background_gradient * cols_f / width)).astype(np.float32),
        (height, width),
    ).copy()
    speck = np.ones(width)
    if noise:
        speck += np.convolve(
            st.speckle * rng.standard_normal(width), np.ones(5) / np.sqrt(5.0), mode="same"
        )
    amp = np.where(has, st.amplitude_dn * np.clip(speck, 0.2, None), 0.0)
    idx = np.flatnonzero(has)
    if idx.size:
        sig = sensor.stripe_sigma_px
        band = int(np.ceil(6 * sig))
        r0 = np.round(centre[idx]).astype(int)
        rows = r0[None, :] + np.arange(-band, band + 1)[:, None]
        good = (rows >= 0) & (rows < height)
        prof = amp[idx][None, :] * np.exp(-0.5 * ((rows - centre[idx][None, :]) / sig) ** 2)
        cc = np.broadcast_to(idx[None, :], rows.shape)
        img[rows[good], cc[good]] += prof[good].astype(np.float32)
    if not noise:
        st = RenderSettings(read_noise_dn=0.0, conversion_gain_dn_per_e=0.0)
    return _noise(img, st, rng, bit_depth), centre


def render_plate_stripe(
    sensor: SensorTruth,
    pose: BoardPose,
    rng: np.random.Generator,
    *,
    half_size_mm: float = 60.0,
    width: int = 1280,
    height: int = 1024,
    bit_depth: int = 8,
    settings: RenderSettings | None = None,
    noise: bool = True,
) -> tuple[Image, FloatArray, FloatArray]:
    """The laser stripe on the flat plate of ``pose`` (ambient light off).

    The plate extends ``half_size_mm`` about the board centre frame origin. Returns the image,
    the true centre row per column and the true camera-frame point per column (W, 3)."""
    st = settings or RenderSettings()
    ln, ld = laser_plane_camera(sensor)
    pn, pd = pose.plane()
    direction = np.cross(ln, pn)
    direction /= np.linalg.norm(direction)
    p0 = np.linalg.lstsq(np.vstack([ln, pn]), np.array([ld, pd]), rcond=None)[0]
    centre_cam = pose.translation_mm
    p0 = p0 + direction * (direction @ (centre_cam - p0))
    s = np.linspace(-2 * half_size_mm, 2 * half_size_mm, 4001)
    pts = p0 + s[:, None] * direction
    local = (pts - pose.translation_mm) @ pose.rotation.as_matrix()
    on_plate = np.all(np.abs(local[:, :2]) <= half_size_mm, axis=1)
    pts = pts[on_plate]
    img, centre = _draw_stripe(sensor, pts, width, height, rng, st, bit_depth, noise)
    # true 3-D point per column: the line point projecting to the column's centre
    truth = np.full((width, 3), np.nan)
    if np.any(np.isfinite(centre)):
        proj = cv2.projectPoints(
            np.ascontiguousarray(pts.reshape(-1, 1, 3)),
            np.zeros(3),
            np.zeros(3),
            sensor.camera_matrix,
            sensor.dist_coeffs,
        )[0]
        u = proj.reshape(-1, 2)[:, 0]
        order = np.argsort(u)
        cols = np.arange(width, dtype=float)
        for j in range(3):
            truth[:, j] = np.interp(cols, u[order], pts[order, j])
        truth[~np.isfinite(centre)] = np.nan
    return img, centre, truth


def render_sphere_stripe(
    sensor: SensorTruth,
    centre_sensor_mm: FloatArray,
    radius_mm: float,
    rng: np.random.Generator,
    *,
    width: int = 1280,
    height: int = 1024,
    bit_depth: int = 8,
    settings: RenderSettings | None = None,
    noise: bool = True,
) -> tuple[Image, FloatArray]:
    """The laser stripe on a sphere (centre in the sensor frame, mm): the arc of the sheet's
    circle on the sphere that is both lit by the emitter and seen by the camera. Returns the
    image and the true centre row per column."""
    st = settings or RenderSettings()
    c = np.asarray(centre_sensor_mm, dtype=float)
    n = sensor.laser_normal
    off = float(n @ (c - sensor.laser_point_mm))
    pts_cam = np.zeros((0, 3))
    if abs(off) < radius_mm:
        rho = np.sqrt(radius_mm**2 - off**2)
        cc = c - off * n
        e1 = np.cross(n, [0.0, 0.0, 1.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        if e2[2] < 0:
            e2 = -e2
        a = np.linspace(0.0, np.pi, 6001)  # the upper half circle (towards the emitter side)
        p = cc + rho * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
        normal = (p - c) / radius_mm
        cam = sensor.camera_rotation.inv().apply(-sensor.camera_translation_mm)
        seen = np.sum((cam - p) * normal, axis=1) > 0
        lit = np.sum((sensor.laser_origin_mm - p) * normal, axis=1) > 0
        ok = seen & lit
        # steep flanks reflect too little light to detect: keep incidence within 70 deg
        inc = np.sum(_unit_rows(sensor.laser_origin_mm - p) * normal, axis=1)
        ok &= inc > np.cos(np.radians(70.0))
        if np.any(ok):
            idx = np.flatnonzero(ok)
            pts_cam = sensor.to_camera(p[idx[0] : idx[-1] + 1])
    img, centre = _draw_stripe(sensor, pts_cam, width, height, rng, st, bit_depth, noise)
    return img, centre


def _unit_rows(v: FloatArray) -> FloatArray:
    out: FloatArray = v / np.linalg.norm(v, axis=1, keepdims=True)
    return out


def plate_poses(
    sensor: SensorTruth,
    board: Chessboard,
    heights_mm: tuple[float, ...] = (-20.0, -10.0, 0.0, 10.0, 20.0),
    tilts_deg: tuple[tuple[float, float], ...] = ((0.0, 0.0), (8.0, 0.0), (0.0, 8.0), (-8.0, -5.0)),
) -> list[BoardPose]:
    """Plate poses for the laser-plane calibration: the plate roughly horizontal in the sensor
    frame at each height ``z_s`` (mm) and tilt (about x_s, y_s, deg), the board centred where
    the camera's optical axis meets the plate. Board -> camera transforms."""
    out = []
    r_cs = sensor.camera_rotation
    cam = r_cs.inv().apply(-sensor.camera_translation_mm)
    axis_s = r_cs.inv().apply(np.array([0.0, 0.0, 1.0]))
    for h in heights_mm:
        for tx, ty in tilts_deg:
            r_ps = Rotation.from_euler("xy", [tx, ty], degrees=True)
            n_s = r_ps.apply([0.0, 0.0, 1.0])
            # optical axis meets the plate z = h (tilted about the point (0, 0, h))
            s = float(n_s @ (np.array([0.0, 0.0, h]) - cam) / (n_s @ axis_s))
            hit = cam + s * axis_s
            origin_s = hit - r_ps.apply(board.centre_mm)
            r_bc = r_cs * r_ps
            out.append(BoardPose(r_bc, sensor.to_camera(origin_s)[0]))
    return out


def chessboard_views(
    sensor: SensorTruth,
    board: Chessboard,
    rng: np.random.Generator,
    n: int = 15,
    max_tilt_deg: float = 30.0,
) -> list[BoardPose]:
    """Varied board poses for the intrinsics calibration (board -> camera): at the working
    distance +-15 %, tilted up to ``max_tilt_deg`` about the board's x and y, turned up to
    15 deg, shifted so the board covers different parts of the image (corners for the
    distortion)."""
    k = sensor.camera_matrix
    dist0 = float(np.linalg.norm(sensor.camera_translation_mm))
    out = []
    for _ in range(n):
        z = dist0 * rng.uniform(0.85, 1.15)
        tilt = rng.uniform(-max_tilt_deg, max_tilt_deg, 2)
        rot = Rotation.from_euler("xyz", [tilt[0], tilt[1], rng.uniform(-15, 15)], degrees=True)
        # where the board centre goes in the image: within the central 30 % each way
        u = rng.uniform(0.35, 0.65) * 2 * k[0, 2]
        v = rng.uniform(0.35, 0.65) * 2 * k[1, 2]
        ray = np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0])
        centre_cam = ray * z
        out.append(BoardPose(rot, centre_cam - rot.apply(board.centre_mm)))
    return out
