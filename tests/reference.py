"""Plain reference implementations that the fast code is checked against. Written for clarity,
not speed: numpy (and PyTorch's max_pool2d where installed), loops where a loop is clearer."""

import math

import numpy as np


def sigmoid(x):
    return (1.0 / (1.0 + np.exp(-x.astype(np.float32)))).astype(np.float32)


def nms_keep(score: np.ndarray, k: int) -> np.ndarray:
    """Max-pool NMS with -inf padding (PyTorch max_pool2d semantics): keep == pooled."""
    r = k // 2
    h, w = score.shape
    padded = np.full((h + 2 * r, w + 2 * r), -np.inf, dtype=np.float32)
    padded[r:r + h, r:r + w] = score
    pooled = np.full_like(score, -np.inf)
    for dy in range(k):
        for dx in range(k):
            pooled = np.maximum(pooled, padded[dy:dy + h, dx:dx + w])
    return score == pooled


def nms_keep_torch(score: np.ndarray, k: int) -> np.ndarray:
    import torch
    import torch.nn.functional as F

    t = torch.from_numpy(score)[None, None]
    pooled = F.max_pool2d(t, k, stride=1, padding=k // 2)
    return (pooled == t)[0, 0].numpy()


def clip_segment(x1, y1, x2, y2, w, h):
    """Liang-Barsky clipping to [0, w] x [0, h], in float32 like the Rust code."""
    f = np.float32
    x1, y1, x2, y2, w, h = map(f, (x1, y1, x2, y2, w, h))
    if max(x1, x2) < 0 or max(y1, y2) < 0 or min(x1, x2) > w or min(y1, y2) > h:  # beyond one side
        return None
    dx, dy = f(x2 - x1), f(y2 - y1)
    t0, t1 = f(0), f(1)
    for p, q in ((-dx, x1), (dx, f(w - x1)), (-dy, y1), (dy, f(h - y1))):
        if p == 0:
            if q < 0:
                return None
        else:
            t = f(q / p)
            if p < 0:
                t0 = max(t0, t)
            else:
                t1 = min(t1, t)
    if t0 > t1:
        return None
    def clamp_to_box(x, y):  # every endpoint is clamped to the box (rounding can leave one out)
        return min(max(f(x), f(0)), w), min(max(f(y), f(0)), h)

    s = clamp_to_box(x1 + dx * t0, y1 + dy * t0) if t0 > 0 else clamp_to_box(x1, y1)
    e = clamp_to_box(x1 + dx * t1, y1 + dy * t1) if t1 < 1 else clamp_to_box(x2, y2)
    return [s[0], s[1], e[0], e[1]]


def bilinear(m, x, y):
    """m at (x, y), bilinear, pixels outside the map counting as 0 (float64)."""
    h, w = m.shape
    x0, y0 = math.floor(x), math.floor(y)
    fx, fy = x - x0, y - y0
    v = 0.0
    for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        if 0 <= x0 + dx < w and 0 <= y0 + dy < h:
            v += wt * float(m[y0 + dy, x0 + dx])
    return v


def align(seg, line, half, span=0.4, along=9, across=7, max_turn_deg=15.0):
    """Segment [x1, y1, x2, y2] (map pixels, float32) turned and moved onto the principal axis of
    the line map (probabilities): sampled (bilinear) on an along x across grid over t in
    -span * L..span * L from the midpoint and o in -half..half across, weights value^2; the new
    direction is the eigenvector of the largest eigenvalue of the weighted covariance, the
    midpoint moves across to the weighted mean, the length is kept. Unchanged when L < 2, the
    weights sum to nothing, the covariance is isotropic, or the turn exceeds max_turn_deg."""
    a, b = np.array(seg[:2], np.float64), np.array(seg[2:], np.float64)
    L = float(np.hypot(*(b - a)))
    if L < 2 or half <= 0:
        return seg
    u = (b - a) / L
    n = np.array([-u[1], u[0]])
    m = (a + b) / 2
    pts, ws = [], []
    for i in range(along):
        t = (2 * i / (along - 1) - 1) * span * L
        for j in range(across):
            o = (2 * j / (across - 1) - 1) * half
            ws.append(bilinear(line, *(m + u * t + n * o)) ** 2)
            pts.append((t, o))
    P, w = np.array(pts), np.array(ws)
    if not w.sum() > 1e-12:
        return seg
    mean = (P * w[:, None]).sum(0) / w.sum()
    D = P - mean
    cov = (D * w[:, None]).T @ D / w.sum()
    vals, vecs = np.linalg.eigh(cov)
    if not vals[1] - vals[0] > 1e-12:  # isotropic: no axis
        return seg
    d = vecs[:, 1] * (1 if vecs[0, 1] >= 0 else -1)  # (along, across) of the major axis, along >= 0
    if not math.degrees(math.atan2(abs(d[1]), d[0])) <= max_turn_deg:
        return seg
    dirn = u * d[0] + n * d[1]
    c = m + n * mean[1]
    return [np.float32(v) for v in (*(c - dirn * L / 2), *(c + dirn * L / 2))]


def _gray_at(gray, p):
    """``gray`` at point p (pixel (c, r) the value at (c + 0.5, r + 0.5)), bilinear, clamped to the border."""
    h, w = gray.shape
    x, y = min(max(p[0] - 0.5, 0.0), w - 1.0), min(max(p[1] - 0.5, 0.0), h - 1.0)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    g = lambda r, c: float(gray[r, c])
    return (1 - fy) * ((1 - fx) * g(y0, x0) + fx * g(y0, x1)) + fy * ((1 - fx) * g(y1, x0) + fx * g(y1, x1))


def edge(seg, gray, reach, span=0.4, along=9, step=0.25, sigma=1.0, max_turn_deg=15.0):
    """Segment [x1, y1, x2, y2] (image pixels, float32) turned and moved onto the edge of ``gray``
    (pixel (c, r) the value at (c + 0.5, r + 0.5); bilinear, clamped to the border): at ``along``
    points t over -span * L..span * L from the midpoint, the profile across the segment at
    offsets o = (k - half - e) * step, k in 0..2 half + 2 e (half = reach / step rounded, at
    least 1; e = ceil(3 sigma / step) + 1), is smoothed by a normalised Gaussian of ``sigma``
    (2e - 1 taps) and differentiated (central differences); the derivatives at o within half steps
    are multiplied by the sign of their sum over all points and clipped at 0; each point's first
    highest value, when not at either end, gives a parabola peak (when it curves down), weight
    value^2; a weighted least-squares line o = c + slope t through them puts the segment on it,
    length kept. Unchanged when fewer than 3 points, no polarity, or a turn over max_turn_deg."""
    a, b = np.array(seg[:2], np.float64), np.array(seg[2:], np.float64)
    L = float(np.hypot(*(b - a)))
    half = int(math.floor(reach / step + 0.5))  # offsets (j - half) * step: the reach rounded to the step
    last = 2 * half
    if not L > 0 or half < 1:
        return seg
    u = (b - a) / L
    n = np.array([-u[1], u[0]])
    m = (a + b) / 2

    e = int(math.ceil(3 * sigma / step)) + 1
    kernel = [math.exp(-0.5 * ((i - (e - 1)) * step / sigma) ** 2) for i in range(2 * e - 1)]
    total = 0.0
    for v in kernel:  # in order, as the decoder sums: near-equal peaks must rank the same
        total += v
    kernel = [v / total for v in kernel]
    ts, grads = [], []
    for i in range(along):
        t = (2 * i / (along - 1) - 1) * span * L
        prof = []
        for k in range(last + 1 + 2 * e):
            p = m + n * ((k - half - e) * step) + u * t
            prof.append(_gray_at(gray, p))
        smooth = []  # smooth[i] at profile index i + e - 1
        for i0 in range(len(prof) - len(kernel) + 1):
            acc = 0.0
            for kv, pv in zip(kernel, prof[i0:i0 + len(kernel)]):
                acc += kv * pv
            smooth.append(acc)
        grads.append([(smooth[j + 2] - smooth[j]) / (2 * step) for j in range(last + 1)])
        ts.append(t)
    G = np.array(grads)
    total = 0.0
    for v in G.ravel():  # in order, as the decoder sums
        total += v
    if not abs(total) > 0:
        return seg
    G = np.maximum(G * np.sign(total), 0.0)
    T, O, W = [], [], []
    for t, g in zip(ts, G):
        j = int(np.argmax(g))
        if j == 0 or j == last:
            continue
        y0, y1, y2 = g[j - 1], g[j], g[j + 1]
        den = y0 - 2 * y1 + y2
        if not den < 0:
            continue
        T.append(t)
        O.append((j - half) * step + 0.5 * (y0 - y2) / den * step)
        W.append(y1 * y1)
    if len(T) < 3:
        return seg
    T, O, W = map(np.array, (T, O, W))
    sw, st, stt, so, sto = W.sum(), (W * T).sum(), (W * T * T).sum(), (W * O).sum(), (W * T * O).sum()
    det = sw * stt - st * st
    if not (sw > 0 and det > 1e-9):
        return seg
    slope = (sw * sto - st * so) / det
    c = (so - slope * st) / sw
    turn = math.atan(slope)
    if not abs(turn) <= math.radians(max_turn_deg):
        return seg
    d = u * math.cos(turn) + n * math.sin(turn)
    mid = m + n * c
    return [np.float32(v) for v in (*(mid - d * L / 2), *(mid + d * L / 2))]


def edge_extend(seg, gray, reach, step=0.5, share=0.5, sigma=1.0, profile_step=0.5, span=0.4, along=9):
    """Segment [x1, y1, x2, y2] (image pixels, float32) with each end grown straight on while the
    edge of ``gray`` continues. Strength at a point: the derivative across the segment, the sum of
    weights o * exp(-o^2 / 2 sigma^2) (o = k * profile_step, |k| <= 3 sigma / profile_step,
    scaled so that a unit ramp gives 1) times the image at the point + o * normal; times the sign
    of its sum over ``along`` points over -span * L..span * L, clipped at 0. Level: share x the
    median of those points' strengths. For each end, at s = (k - half) * step outward (half =
    reach / step rounded, at least 1), k = 0, 1, ...: unchanged when the strength at k = 0 is under
    the level; else the end moves to the linear crossing of the level between the last point at
    or above it and the first under it (at least 0), or to half * step when none falls under."""
    a, b = np.array(seg[:2], np.float64), np.array(seg[2:], np.float64)
    L = float(np.hypot(*(b - a)))
    half = int(math.floor(reach / step + 0.5))
    if not L > 0 or half < 1:
        return seg
    u = (b - a) / L
    n = np.array([-u[1], u[0]])
    m = (a + b) / 2
    e = int(math.floor(3 * sigma / profile_step + 0.5))
    weights = [k * profile_step * math.exp(-0.5 * (k * profile_step / sigma) ** 2) for k in range(-e, e + 1)]
    norm = 0.0
    for k, v in zip(range(-e, e + 1), weights):
        norm += v * k * profile_step
    weights = [v / norm for v in weights]

    def deriv(p):
        acc = 0.0
        for k, wt in zip(range(-e, e + 1), weights):
            acc += wt * _gray_at(gray, p + n * (k * profile_step))
        return acc

    inside = [deriv(m + u * ((2 * i / (along - 1) - 1) * span * L)) for i in range(along)]
    total = 0.0
    for v in inside:
        total += v
    if not abs(total) > 0:
        return seg
    sign = 1.0 if total > 0 else -1.0
    level = share * sorted(max(v * sign, 0.0) for v in inside)[along // 2]
    if not level > 0:
        return seg

    def grown(end, out):
        strength = lambda k: max(deriv(end + out * ((k - half) * step)) * sign, 0.0)
        before = strength(0)
        if before < level:
            return end
        for k in range(1, 2 * half + 1):
            now = strength(k)
            if now < level:
                s = (k - 1 - half) * step + step * (before - level) / (before - now)
                return end + out * max(s, 0.0)
            before = now
        return end + out * (half * step)

    p, q = grown(a, -u), grown(b, u)
    return [np.float32(v) for v in (*p, *q)]


def snap(seg, line, reach, step=0.25, margin=0.15):
    """Segment [x1, y1, x2, y2] (map pixels, float32) moved sideways onto the ridge of the line map
    (probabilities): at k = max(6, floor(L / 2)) points along its middle 1 - 2 * margin, the offset
    across it in -reach..reach (steps of `step`) with the highest bilinear value, refined by a
    parabola through the values 1 px either side, is kept when it is not at either end of the range; a straight
    line fitted to the kept offsets (least squares, weights value^2) moves each end by its value
    there, unless that is more than `reach` or fewer than 3 points were kept."""
    a, b = np.array(seg[:2], np.float64), np.array(seg[2:], np.float64)
    L = float(np.hypot(*(b - a)))
    last = int(math.floor(2 * reach / step + 1e-6))
    if L < 4 or last < 2:
        return seg
    u = (b - a) / L
    n = np.array([-u[1], u[0]])
    k = max(6, int(math.floor(L / 2)))
    t0, t1 = margin * L, (1 - margin) * L
    ts, offs, ws = [], [], []
    for i in range(k):
        t = t0 + i * (t1 - t0) / (k - 1)
        p = a + u * t
        v = [bilinear(line, *(p + n * (-reach + j * step))) for j in range(last + 1)]
        jm = int(np.argmax(v))
        if jm in (0, last):
            continue
        om = -reach + jm * step
        c = p + n * om
        y0, y1, y2 = bilinear(line, *(c - n)), v[jm], bilinear(line, *(c + n))
        den = y0 - 2 * y1 + y2
        frac = min(max(0.5 * (y0 - y2) / den, -0.5), 0.5) if abs(den) > 1e-12 else 0.0
        ts.append(t)
        offs.append(om + frac)
        ws.append(y1 * y1)
    if len(ts) < 3:
        return seg
    t, o, w = map(np.array, (ts, offs, ws))
    A = np.stack([np.ones_like(t), t], 1) * np.sqrt(w)[:, None]
    (c0, c1), *_ = np.linalg.lstsq(A, o * np.sqrt(w), rcond=None)
    s0, s1 = c0, c0 + c1 * L
    if not (abs(s0) <= reach and abs(s1) <= reach):
        return seg
    return [np.float32(v) for v in (*(a + n * s0), *(b + n * s1))]


def on_ridge(line, q, n, tau, reach, step):
    """Whether point q (inside the map) is on a ridge along the direction of normal n: the highest
    bilinear line-map value across (offsets -reach..reach in steps of `step`) exceeds tau and is not
    at either end of the offsets."""
    h, w = line.shape
    if not (0 <= q[0] <= w - 1 and 0 <= q[1] <= h - 1):
        return False
    last = int(round(2 * reach / step))
    v = [bilinear(line, *(q + n * (-reach + j * step))) for j in range(last + 1)]
    jm = int(np.argmax(v))
    return v[jm] > tau and 0 < jm < last


def move_ends(seg, f):
    """Segment [x1, y1, x2, y2] (map pixels) with each end e moved to f(e, outward, normal, L),
    outward the unit direction away from the other end; unchanged when shorter than 4."""
    a, b = np.array(seg[:2], np.float64), np.array(seg[2:], np.float64)
    L = float(np.hypot(*(b - a)))
    if L < 4:
        return seg
    u = (b - a) / L
    n = np.array([-u[1], u[0]])
    return [np.float32(v) for v in (*f(a, -u, n, L), *f(b, u, n, L))]


def extend(seg, line, tau, reach=1.5, step=0.5, backoff=1.5):
    """Segment [x1, y1, x2, y2] (map pixels, float32) with each end grown straight on, one map
    pixel at a time, while at the next point (inside the map) the highest bilinear line-map value
    across the segment (offsets -reach..reach in steps of `step`) exceeds tau and is not at either
    end of the offsets; the end then moves back by `backoff` (not past where it was)."""
    def grow(e, d, n, L):
        k = 0
        while on_ridge(line, e + d * (k + 1), n, tau, reach, step):
            k += 1
        return e + d * max(k - backoff, 0.0)

    return move_ends(seg, grow)


def trim(seg, line, tau, reach=1.5, step=0.5):
    """Segment [x1, y1, x2, y2] (map pixels, float32) with each end pulled back onto the ridge:
    at k = 0, 1, ..., floor(L / 3) map pixels inward from the end, the first point that passes
    `extend`'s ridge test with tau gives the new end, one map pixel before it (k - 1, not less than
    0); no such point leaves the end."""
    def pull(e, d, n, L):
        hit = next((k for k in range(int(math.floor(L / 3)) + 1) if on_ridge(line, e - d * k, n, tau, reach, step)), None)
        return e if hit is None else e - d * max(hit - 1, 0)

    return move_ends(seg, pull)


def merge(segs, tol, weight, angle_deg=3.0):
    """``merge``: ``segs`` a list of ``([x1, y1, x2, y2], score)`` best first, in map pixels.
    Each joins the first merged segment so far (best first) that has both its ends within ``tol``
    of it, or of its line with directions within ``angle_deg`` and overlapping extents (then the
    merged one grows to the union); score ``1 - (1 - s) * prod(1 - weight * s_i)``."""
    def dist(p, a, b):
        d = b - a
        t = 0.0 if d @ d == 0 else min(1.0, max(0.0, ((p - a) @ d) / (d @ d)))
        return float(np.hypot(*(a + t * d - p)))

    tol, weight = float(tol), float(weight)  # float64 from here, as in tplsd-core
    groups = []  # [seg, origin, dir, lo, hi, 1 - score, length, score, joined]
    for seg, score in segs:
        a, b = np.array(seg[:2], np.float64), np.array(seg[2:], np.float64)
        length = float(np.hypot(*(b - a)))
        u = (b - a) / length if length > 0 else np.array([1.0, 0.0])
        p = min(max(float(score), 0.0), 1.0)
        for g in groups:
            o, gu, lo, hi = g[1], g[2], g[3], g[4]
            ga, gb = o + lo * gu, o + hi * gu
            if dist(a, ga, gb) <= tol and dist(b, ga, gb) <= tol:
                g[5] *= 1 - weight * p
                g[8] = True
                break
            n = np.array([-gu[1], gu[0]])
            if abs(u @ gu) < np.cos(np.radians(angle_deg)) or abs((a - o) @ n) > tol or abs((b - o) @ n) > tol:
                continue
            ta, tb = (a - o) @ gu, (b - o) @ gu
            if min(ta, tb) <= hi and max(ta, tb) >= lo:
                g[3], g[4] = min(lo, ta, tb), max(hi, ta, tb)
                g[5] *= 1 - weight * p
                g[8] = True
                break
        else:
            groups.append([seg, a, u, 0.0, length, 1 - p, length, score, False])
    out = []
    for seg, o, u, lo, hi, miss, length, score, joined in groups:
        if lo != 0.0 or hi != length:  # grown: the new ends, in float32 as tplsd-core gives them
            seg = [np.float32(v) for v in (*(o + lo * u), *(o + hi * u))]
        out.append((seg, np.float32(1 - miss) if joined else score))  # a segment alone keeps its score
    return sorted(out, key=lambda t: -t[1])  # stable: ties keep the order of their best pieces


def decode(root, disp_chw, line=None, *, alpha=0.5, logits=False, k=5, threshold=0.25, top_k=None,
           min_length=0.0, length_scale=0.0, align_half=0.0, snap_reach=0.0, extend_tau=0.0, trim_tau=0.0, merge_tol=0.0,
           merge_weight=0.2, scale=(1.0, 1.0), clip=True, canonical=True, nms=nms_keep, edge_reach=0.0,
           edge_extend_reach=0.0, gray=None):
    """TP-LSD / M-LSD decoding, step by step (``edge_reach`` and ``edge_extend_reach``: refine.edge_px
    and refine.edge_extend_px, with ``gray`` the image's mean of red, green and blue)."""
    root = root.astype(np.float32)
    f = sigmoid if logits else (lambda a: a.astype(np.float32))
    score = f(root)
    if line is not None and alpha != 0:
        score = (score * np.power(f(line), np.float32(alpha))).astype(np.float32)
    keep = nms(score, k) & (score > threshold)
    h, w = score.shape
    flat = score.ravel()
    idx = np.flatnonzero(keep.ravel())
    order = np.lexsort((idx, -flat[idx]))  # descending score, then ascending index
    idx = idx[order]
    if top_k is not None:
        idx = idx[:top_k]
    found = []
    for i in idx:
        r, c = divmod(int(i), w)
        d = disp_chw[:, r, c].astype(np.float32)
        length = np.sqrt((d[0] - d[2]) ** 2 + (d[1] - d[3]) ** 2)
        if min_length > 0 and length <= min_length:
            continue
        s = flat[i]
        if length_scale > 0:  # the score times 1 - exp(-length / length_scale), in float64
            s = np.float32(np.float64(s) * -np.expm1(-np.float64(length) / np.float64(np.float32(length_scale))))
            if not s > threshold:
                continue
        x, y = np.float32(c), np.float32(r)
        found.append(([x + d[0], y + d[1], x + d[2], y + d[3]], s))  # map pixels
    if length_scale > 0:
        found.sort(key=lambda t: -t[1])  # stable: ties keep the peaks' order
    segs = []
    for m, s in found:
        if align_half > 0:
            m = align(m, f(line), align_half)
        if snap_reach > 0:
            m = snap(m, f(line), snap_reach)
        if extend_tau > 0:
            m = extend(m, f(line), extend_tau)
        if trim_tau > 0:
            m = trim(m, f(line), trim_tau)
        segs.append((m, s))
    if merge_tol > 0:
        segs = merge(segs, merge_tol, merge_weight)
    lines, scores = [], []
    sx, sy = np.float32(scale[0]), np.float32(scale[1])
    for m, score in segs:
        seg = [m[0] * sx, m[1] * sy, m[2] * sx, m[3] * sy]
        length = float(np.hypot(np.float32(m[2] - m[0]), np.float32(m[3] - m[1])))
        ux, uy = ((float(m[2]) - float(m[0])) / length, (float(m[3]) - float(m[1])) / length) if length > 0 else (1, 0)
        if edge_reach > 0 and length >= 2:
            seg = edge(seg, gray, min(edge_reach, 4.0) * math.hypot(-uy * float(sx), ux * float(sy)))
        if edge_extend_reach > 0 and length >= 2:
            seg = edge_extend(seg, gray, min(edge_extend_reach, 4.0) * math.hypot(ux * float(sx), uy * float(sy)))
        if clip:
            seg = clip_segment(*seg, np.float32(w) * sx, np.float32(h) * sy)
            if seg is None:  # no part of it in the image
                continue
        if canonical and (seg[2] < seg[0] or (seg[2] == seg[0] and seg[3] < seg[1])):
            seg = [seg[2], seg[3], seg[0], seg[1]]
        lines.append(seg)
        scores.append(score)
    return np.array(lines, np.float32).reshape(-1, 4), np.array(scores, np.float32)


def lcnn_sap(preds, gts, thresholds=(5, 10, 15)):
    """L-CNN's sAP (lcnn/metric.py msTPFP + ap, eval-sAP.py pooling), in NumPy, 128 frame.
    ``preds``/``gts`` are lists of (lines (N, 4) x1 y1 x2 y2 in the 128 frame, scores) / lines,
    each image's predictions in descending score order. Returns {t: AP in percent}."""
    out = {}
    n_gt = sum(len(g) for g in gts)
    for t in thresholds:
        tps, fps, scores = [], [], []
        for (p, s), g in zip(preds, gts):
            p = np.asarray(p, np.float64).reshape(-1, 2, 2)
            g = np.asarray(g, np.float64).reshape(-1, 2, 2)
            tp, fp = np.zeros(len(p)), np.zeros(len(p))
            if len(g) and len(p):
                diff = ((p[:, None, :, None] - g[:, None]) ** 2).sum(-1)
                diff = np.minimum(diff[:, :, 0, 0] + diff[:, :, 1, 1], diff[:, :, 0, 1] + diff[:, :, 1, 0])
                choice, dist = np.argmin(diff, 1), np.min(diff, 1)
                hit = np.zeros(len(g), bool)
                for i in range(len(p)):
                    if dist[i] < t and not hit[choice[i]]:
                        hit[choice[i]] = True
                        tp[i] = 1
                    else:
                        fp[i] = 1
            else:
                fp[:] = 1
            tps.append(tp)
            fps.append(fp)
            scores.append(np.asarray(s, np.float64))
        tp, fp, sc = np.concatenate(tps), np.concatenate(fps), np.concatenate(scores)
        order = np.argsort(-sc, kind="stable")
        tp, fp = np.cumsum(tp[order]) / n_gt, np.cumsum(fp[order]) / n_gt
        recall = np.concatenate(([0.0], tp, [1.0]))
        precision = np.concatenate(([0.0], tp / np.maximum(tp + fp, 1e-9), [0.0]))
        for i in range(precision.size - 1, 0, -1):
            precision[i - 1] = max(precision[i - 1], precision[i])
        i = np.where(recall[1:] != recall[:-1])[0]
        out[t] = 100 * float(np.sum((recall[i + 1] - recall[i]) * precision[i + 1]))
    return out


def tplsd_lap(preds, gts, f=24.0, eta_theta=10.0, eta_l=0.5):
    """TP-LSD's LAP (Metrics/LAP), written out plainly in the 128 frame: each detection, in pooled
    descending confidence, takes its best-LMS ground truth of its image; a TP iff LMS >= 0.5 and
    that ground truth is unused. Every ground truth counts as a positive, a zero-length one too
    (its plane normal is NaN, so nothing ever matches it). Returns the reference's AP in percent
    (recall and precision sorted independently)."""
    def normal(l, c):
        a = np.array([(l[0] - c[0]) / f, (l[1] - c[1]) / f, 1.0])
        b = np.array([(l[2] - c[0]) / f, (l[3] - c[1]) / f, 1.0])
        n = np.cross(a, b)
        with np.errstate(invalid="ignore", divide="ignore"):
            return n / np.linalg.norm(n)

    def lms(p, g):
        c = ((g[0] + g[2]) / 2, (g[1] + g[3]) / 2)
        with np.errstate(invalid="ignore"):
            theta = np.degrees(np.arccos(np.clip(normal(g, c) @ normal(p, c), -1, 1)))
        theta = 180 - theta if theta > 90 else theta
        if not theta < eta_theta:  # NaN for a zero-length segment
            return 0.0
        d = np.array([g[2] - g[0], g[3] - g[1]])
        lg = np.hypot(*d)
        u = d / lg
        t = sorted([(p[0] - g[0]) * u[0] + (p[1] - g[1]) * u[1], (p[2] - g[0]) * u[0] + (p[3] - g[1]) * u[1]])
        lo, hi = np.clip(t, 0, lg)
        cov = hi - lo
        if cov <= 0 or cov / lg < eta_l:
            return 0.0
        s = np.array([p[2] - p[0], p[3] - p[1]])
        lp = np.hypot(*s)
        phi = np.arccos(np.clip(s @ d / lp / lg, -1, 1))
        r_pred = abs(cov / np.cos(phi)) / lp
        if not r_pred >= eta_l:
            return 0.0
        return (1 - theta / eta_theta) * float(np.clip((cov / lg + r_pred) / 2, 0, 1))

    dets = sorted(((s, i, np.asarray(l, float)) for i, (ls, ss) in enumerate(preds) for l, s in zip(ls, ss)),
                  key=lambda d: -d[0])
    used = [np.zeros(len(g), bool) for g in gts]
    npos = sum(len(g) for g in gts)
    tp = []
    for _, i, p in dets:
        scores = [lms(p, np.asarray(g, float)) for g in gts[i]]
        j = int(np.argmax(scores)) if scores else -1
        ok = j >= 0 and scores[j] >= 0.5 and not used[i][j]
        if ok:
            used[i][j] = True
        tp.append(ok)
    tp = np.array(tp, float)
    atp, afp = np.cumsum(tp), np.cumsum(1 - tp)
    rec = sorted(atp / npos)
    prec = sorted(atp / np.maximum(atp + afp, 1e-12))[::-1]
    mrec, mpre = [0.0] + list(rec) + [1.0], [0.0] + list(prec) + [0.0]
    for k in range(len(mpre) - 1, 0, -1):
        mpre[k - 1] = max(mpre[k - 1], mpre[k])
    return 100 * sum((mrec[k] - mrec[k - 1]) * mpre[k] for k in range(1, len(mrec)) if mrec[k] != mrec[k - 1])
