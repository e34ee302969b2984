"""Sub-pixel marker corners from a frame (step 2 of `marker_fit`): each side
of a detected square re-located at the 50 % crossing of intensity profiles
across it, a line per side, the corners at their intersections. One
compiled kernel (handover/jit.py) behind `refine_corners_edges`."""

import numpy as np

from handover.jit import kernel


def refine_corners_edges(gray: np.ndarray, corners: np.ndarray, bits: int) -> np.ndarray:
    """Corners of a marker as intersections of its sides, each located at the
    50 % intensity crossing of profiles across it (sub-pixel, unbiased for a
    symmetric blur).

    Profiles span ±0.85 of a marker bit across each side (the black border is
    one bit wide, the white quiet zone outside as well), sampled every 0.2 px
    with bilinear interpolation, at points spread over the middle 60 % of the
    side (away from the corners).

    Args:
        gray: the image, (h, w) uint8 or float.
        corners: OpenCV's corners, (4, 2) (or (1, 4, 2)), in detection order.
        bits: marker bits across, the black border included (markerSize + 2).

    Returns:
        (4, 2) refined corners in the same order; the input corners when a
        side has too few usable profiles.
    """
    c = np.ascontiguousarray(corners, dtype=np.float64).reshape(4, 2)
    side = mean_side_px(c)
    reach = min(max(0.85 * side / bits, 0.8), 4.0)
    offsets = np.arange(-reach, reach + 1e-9, 0.2)
    img = np.asarray(gray)
    if img.dtype not in (np.uint8, np.float32, np.float64):
        img = img.astype(np.float32)
    refined = np.empty((4, 2))
    if not _refine_corners_into(np.ascontiguousarray(img), c, offsets, refined):
        return c
    # A refinement that moved a corner by more than a bit is a failure.
    if _largest_move(refined, c) > max(1.5, side / bits):
        return c
    return refined


@kernel
def mean_side_px(c) -> float:
    """The mean length of a quadrilateral's four sides (corners c (4, 2),
    in order) [px]: numpy's np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0),
    axis=1)), in its order of additions, without its ~40 µs of calls (the
    detector asks twice a marker a frame)."""
    d = np.empty(4)
    for i in range(4):
        j = (i + 1) % 4
        dx, dy = c[i, 0] - c[j, 0], c[i, 1] - c[j, 1]
        d[i] = np.sqrt(dx * dx + dy * dy)
    return (((d[0] + d[1]) + d[2]) + d[3]) / 4.0


@kernel
def _largest_move(a, b) -> float:
    """max_i |a_i − b_i| over the rows of two (4, 2) corner arrays [px]."""
    largest = 0.0
    for i in range(a.shape[0]):
        dx, dy = a[i, 0] - b[i, 0], a[i, 1] - b[i, 1]
        largest = max(largest, np.sqrt(dx * dx + dy * dy))
    return largest


@kernel
def _bilinear(img, x, y):
    """img at (x, y) [px], bilinear, the border replicated (cv2.remap's
    INTER_LINEAR with BORDER_REPLICATE, in floating point)."""
    h, w = img.shape
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0
    xa, xb = min(max(x0, 0), w - 1), min(max(x0 + 1, 0), w - 1)
    ya, yb = min(max(y0, 0), h - 1), min(max(y0 + 1, 0), h - 1)
    top = (1.0 - fx) * img[ya, xa] + fx * img[ya, xb]
    bottom = (1.0 - fx) * img[yb, xa] + fx * img[yb, xb]
    return (1.0 - fy) * top + fy * bottom


@kernel
def _edge_line(img, ax, ay, bx, by, cx, cy, offsets, line):
    """The side a -> b as a line n·p = d (line = [n_x, n_y, d]) through the
    50 % crossings of profiles across it (see `refine_corners_edges`);
    False when too few profiles are usable."""
    length = np.sqrt((bx - ax) ** 2 + (by - ay) ** 2)
    if length < 2.0:
        return False
    dx, dy = (bx - ax) / length, (by - ay) / length
    nx, ny = dy, -dx
    if (0.5 * (ax + bx) - cx) * nx + (0.5 * (ay + by) - cy) * ny < 0.0:
        nx, ny = -nx, -ny  # outward: from the black border to the white quiet zone
    m = offsets.shape[0]
    k3 = max(1, m // 3)
    count = max(4, int(0.6 * length))
    prof = np.empty(m)
    ex, ey = np.empty(count), np.empty(count)
    used = 0
    for i in range(count):
        t = 0.2 + 0.6 * i / (count - 1)
        px, py = ax + t * length * dx, ay + t * length * dy
        for j in range(m):
            prof[j] = _bilinear(img, px + offsets[j] * nx, py + offsets[j] * ny)
        dark = prof[:k3].mean()
        bright = prof[m - k3:].mean()
        if bright - dark <= 20.0:
            continue
        half = 0.5 * (dark + bright)
        # The profile's first dark-to-bright crossing of the half level, outward.
        for j in range(m - 1):
            if prof[j] <= half < prof[j + 1]:
                o = offsets[j] + (half - prof[j]) / (prof[j + 1] - prof[j]) * (
                    offsets[j + 1] - offsets[j])
                ex[used], ey[used] = px + o * nx, py + o * ny
                used += 1
                break
    if used < 3:
        return False
    # The total-least-squares line: through the mean, along the principal axis.
    mx, my = ex[:used].mean(), ey[:used].mean()
    sxx = syy = sxy = 0.0
    for i in range(used):
        sxx += (ex[i] - mx) ** 2
        syy += (ey[i] - my) ** 2
        sxy += (ex[i] - mx) * (ey[i] - my)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    line[0], line[1] = -np.sin(angle), np.cos(angle)
    line[2] = line[0] * mx + line[1] * my
    return True


@kernel
def _refine_corners_into(img, c, offsets, out):
    """`refine_corners_edges`: each corner the intersection of its two
    sides' lines; False when a side or an intersection fails."""
    cx, cy = c[:, 0].mean(), c[:, 1].mean()
    lines = np.empty((4, 3))
    for i in range(4):
        k = (i + 1) % 4
        if not _edge_line(img, c[i, 0], c[i, 1], c[k, 0], c[k, 1], cx, cy, offsets, lines[i]):
            return False
    for i in range(4):
        p, q = lines[(i - 1) % 4], lines[i]
        det = p[0] * q[1] - p[1] * q[0]
        if abs(det) < 1e-6:
            return False
        out[i, 0] = (p[2] * q[1] - p[1] * q[2]) / det
        out[i, 1] = (p[0] * q[2] - p[2] * q[0]) / det
    return True
