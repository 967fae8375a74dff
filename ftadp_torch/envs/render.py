"""A frame of the robot for ``render_mode="rgb_array"``, drawn with NumPy alone (no
plotting library, no backend): the path travelled, the pose, and the speeds against the
reference."""

from __future__ import annotations

import numpy as np

H, W = 240, 240  # the path's square
BAR_H = 60  # the gauges' strip below it
WHITE, GREY, BLACK = (255, 255, 255), (200, 200, 200), (0, 0, 0)
BLUE, RED, GREEN = (31, 119, 180), (214, 39, 40), (44, 160, 44)


def _disc(img: np.ndarray, r: int, c: int, radius: int, color) -> None:
    rr, cc = np.ogrid[: img.shape[0], : img.shape[1]]
    img[(rr - r) ** 2 + (cc - c) ** 2 <= radius * radius] = color


def _line(img: np.ndarray, p0, p1, color, n: int = 40) -> None:
    rows = np.linspace(p0[0], p1[0], n).round().astype(int)
    cols = np.linspace(p0[1], p1[1], n).round().astype(int)
    ok = (rows >= 0) & (rows < img.shape[0]) & (cols >= 0) & (cols < img.shape[1])
    img[rows[ok], cols[ok]] = color


def _gauge(img: np.ndarray, row: int, value: float, target: float, scale: float, color) -> None:
    """A horizontal bar from the centre for ``value`` and a black tick at ``target``."""
    mid, half = W // 2, W // 2 - 8
    img[row - 6 : row + 7, 8 : W - 8] = GREY
    end = int(round(mid + half * np.clip(value / scale, -1, 1)))
    lo, hi = sorted((mid, end))
    img[row - 6 : row + 7, lo : hi + 1] = color
    tick = int(round(mid + half * np.clip(target / scale, -1, 1)))
    img[row - 9 : row + 10, max(tick - 1, 0) : tick + 2] = BLACK


def draw_frame(
    path: np.ndarray, heading: float, x: np.ndarray, xd: np.ndarray, action: np.ndarray
) -> np.ndarray:
    """``uint8 [H + BAR_H, W, 3]``: the path ``(X, Y)`` (m, ``[k, 2]``) scaled to fit, the
    robot at its end with its ``heading`` (rad); below, the speed ``v`` and the yaw rate
    ``omega`` (``x``) as bars against their references (``xd``, black ticks) and the two
    scaled torques (``action`` in ``[-1, 1]``)."""
    img = np.full((H + BAR_H, W, 3), WHITE, dtype=np.uint8)
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    path = path[np.isfinite(path).all(-1)]
    if len(path):
        lo, hi = path.min(0), path.max(0)
        span = max(float((hi - lo).max()), 1.0)  # at least a 1 m square
        centre = 0.5 * (lo + hi)
        scale = (H - 30) / span

        def px(p):  # world (X right, Y up) -> pixel (row, col)
            return (H / 2 - (p[1] - centre[1]) * scale, W / 2 + (p[0] - centre[0]) * scale)

        pts = np.array([px(p) for p in path]).round().astype(int)
        ok = (pts[:, 0] >= 0) & (pts[:, 0] < H) & (pts[:, 1] >= 0) & (pts[:, 1] < W)
        img[pts[ok, 0], pts[ok, 1]] = BLUE
        r, c = pts[-1]
        if np.isfinite(heading):
            tip = (r - 14 * np.sin(heading), c + 14 * np.cos(heading))
            _line(img, (r, c), tip, BLACK)
        _disc(img, int(r), int(c), 5, RED)
    img[H, :] = BLACK
    x = np.nan_to_num(np.asarray(x, dtype=float))
    _gauge(img, H + 14, x[0], xd[0], 2.0, BLUE)  # v, m/s, full scale 2
    _gauge(img, H + 32, x[1], xd[1], 1.0, BLUE)  # omega, rad/s, full scale 1
    a = np.nan_to_num(np.asarray(action, dtype=float))
    _gauge(img, H + 50, float(a[0] - a[1]) / 2, 0.0, 1.0, GREEN)  # torque difference
    return img
