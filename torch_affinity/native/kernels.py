"""The fused per-candidate loops of the native engine, compiled with Numba.

Each function repeats, operation for operation, the arithmetic of the torch reference it names
(``sequences``, ``samplers.environment``, ``samplers.product``, ``samplers.cosine``, ``samplers.mixture``,
``samplers.affinity``, ``affinity_map``, ``gather._Moments``), so both engines make the same
decisions and agree on every estimate up to the order of float64 sums. Everything runs with
``nogil=True`` (threads own groups of points end to end) and ``cache=True`` (compiled once per
machine, loaded from disk by later processes).

Sampler kinds: :data:`ENV`, :data:`COSINE`, :data:`MIXTURE` (environment with probability
``fraction``, else cosine); with the product sampler's tables given, it takes the environment
sampler's place in :data:`ENV` and :data:`MIXTURE`. Rule kinds: :data:`NO_RULE` (a = 1), :data:`PAPER`, :data:`EFFICIENT`.
Sequence kinds: :data:`HALTON`, :data:`RANDOM`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

ENV, COSINE, MIXTURE = 0, 1, 2
NO_RULE, PAPER, EFFICIENT = 0, 1, 2
DIMMED, SETTLED, VISIBLE, SAVED = 5, 6, 7, 8  # columns of the efficient rule's per-point stats
STATS = 9
HALTON, RANDOM = 0, 1
CANDIDATES, TRACED = 0, 1

# Copies of the reference's constants (a change elsewhere would not invalidate Numba's cache;
# tests/test_engines.py checks they are equal).
TWO_PI = 2.0 * math.pi
INV_PI = 1.0 / math.pi
INSIDE = 1.0 - 2.0**-32
MIX_TOP = 1.0 - 2.0**-53
MIN_AFFINITY = 1e-6
ALL_OF = 1.0 - 1e-9
SHARE_KAPPA = 4.0
DARK_ACCEPTANCE = 0.02
GROUP_DARK_ACCEPTANCE = 0.5
LIT_REACH = 2
BRIGHT_CELL = 1.5
MIN_VISIBLE = 1e-3
LUM_R, LUM_G, LUM_B = 0.2126, 0.7152, 0.0722
MASK32 = 0xFFFFFFFF

# No reference counting (``_nrt=False``): the kernels allocate nothing, and without it every array
# handed to an inlined helper costs an atomic incref/decref pair per candidate (about 10 ns).
_jit = njit(cache=True, nogil=True, error_model="numpy", _nrt=False)
_inline = njit(cache=True, nogil=True, error_model="numpy", inline="always", _nrt=False)


@_inline
def hash32(x):
    """``sequences.hash32``: the lowbias32 finaliser on a 32-bit value held in an int64."""
    x = x & MASK32
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & MASK32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & MASK32
    return x ^ (x >> 16)


@_inline
def hash_unit(point_hash, counter):
    """``sequences._hash_to_unit``: float64 in [0, 1)."""
    return float(hash32(point_hash + counter * 0x27D4EB2F)) * 2.0**-32


@_inline
def radical_inverse(index, base):
    """``sequences.radical_inverse`` of one index (same operations, same rounding)."""
    result = 0.0
    scale = 1.0 / base
    i = index
    while i > 0:
        result += float(i % base) * scale
        i = i // base
        scale /= base
    return result


@_inline
def frac_sum(a, b):
    """``(a + b).frac_()`` of two numbers in [0, 1)."""
    s = a + b
    return s - math.floor(s)


@_inline
def guide_cell(u, row, buckets):
    """The index of ``u``'s cell in row ``row`` of guide tables of ``buckets`` cells."""
    cell = int(u * buckets)
    if cell > buckets - 1:
        cell = buckets - 1
    return cell + row * (buckets + 1)


@_inline
def invert_cdf(cdf, guide, u, row, bins, buckets):
    """``distribution.invert_cdf`` for one ``u``: the guide cell brackets the bin, then a binary
    search until the bracket closes (the reference's fixed step count only repeats the last
    step once it has closed: the same bin)."""
    cell = guide_cell(u, row, buckets)
    lo = guide[cell]
    hi = guide[cell + 1]
    base = row * (bins + 1)
    while lo < hi:
        mid = (lo + hi + 1) >> 1
        if cdf[base + mid] <= u:
            lo = mid
        else:
            hi = mid - 1
    return lo


@_inline
def clamp(x, lo, hi):
    return lo if x < lo else (hi if x > hi else x)


@_inline
def to_map(x, y, z, R):
    """``EnvironmentMap.to_map`` of one world direction: its map-frame (x, y, z)."""
    return x * R[0] + y * R[3] + z * R[6], x * R[1] + y * R[4] + z * R[7], x * R[2] + y * R[5] + z * R[8]


@_inline
def guess_acos(x):
    """acos(x) to about 1e-4 (Abramowitz and Stegun 4.4.45): a starting row, never the answer."""
    a = abs(x)
    r = math.sqrt(max(1.0 - a, 0.0)) * (1.5707288 + a * (-0.2121144 + a * (0.0742610 - 0.0187293 * a)))
    return r if x >= 0 else math.pi - r


@_inline
def guess_azimuth(x, y):
    """atan2(y, x) mapped to [0, 2 pi), to about 1e-5: a starting column, never the answer."""
    ax, ay = abs(x), abs(y)
    big = ax if ax > ay else ay
    z = (ax if ax < ay else ay) / (big if big > 0 else 1.0)
    z2 = z * z
    t = z * (0.99997726 + z2 * (-0.33262347 + z2 * (0.19354346 + z2 * (-0.11643287 + z2 * (0.05265332 - 0.01172120 * z2)))))
    if ay > ax:
        t = 0.5 * math.pi - t
    if x < 0:
        t = math.pi - t
    if y < 0:
        t = TWO_PI - t
    return t


@_inline
def past_edge(k, mx, my, upper, W, col_cos, col_sin):
    """``EnvironmentMap._past_edge``: whether (x, y) is at or past the first edge of column k."""
    first_half = 2 * k <= W
    ahead = my * col_cos[k] - mx * col_sin[k] >= 0
    return (first_half and ahead) if upper else (first_half or ahead)


@_inline
def env_pixel(wx, wy, wz, R, H, W, cos_edges, col_cos, col_sin):
    """``EnvironmentMap.pixel_index`` of one world direction, (row, col): the same edge tests,
    from a guess of the angles (a few ns instead of libm's acos and atan2, about 45 ns)."""
    mx, my, mz = to_map(wx, wy, wz, R)
    row = clamp(int(guess_acos(clamp(mz, -1.0, 1.0)) * (H / math.pi)), 0, H - 1)
    while row > 0 and not (cos_edges[row] >= mz):
        row -= 1
    while row < H - 1 and cos_edges[row + 1] >= mz:
        row += 1
    if mx == 0.0 and my == 0.0:
        return row, 0
    upper = my > 0.0 or (my == 0.0 and mx > 0.0)
    col = clamp(int(guess_azimuth(mx, my) * (W / TWO_PI)), 0, W - 1)
    while col > 0 and not past_edge(col, mx, my, upper, W, col_cos, col_sin):
        col -= 1
    while col < W - 1 and past_edge(col + 1, mx, my, upper, W, col_cos, col_sin):
        col += 1
    return row, col


_R6, _R12, _R20, _R30, _R42, _R56, _R72, _R90 = (1.0 / k for k in (6, 12, 20, 30, 42, 56, 72, 90))
SMALL_ANGLE = 0.05
"""Widest pixel (in phi, radians) whose in-pixel offset takes the polynomial sine and cosine."""


@_inline
def place_in_pixel(row, col, f0, f1, cos_edges, R, identity, col_cos, col_sin, step):
    """The end of ``samplers.environment._choose_pixels`` and ``_directions``: the world direction
    at offsets ``f0`` (cos(theta), already clamped) and ``f1`` (phi) inside pixel (row, col).

    The sine and cosine of the in-pixel azimuth come from the column edge's tabulated values and
    Taylor polynomials of the offset ``d < step`` (exact to 1e-17 for ``step <= SMALL_ANGLE``,
    libm for wider pixels): a few ulps from libm's.
    """
    e0 = cos_edges[row]
    cos_t = e0 + f0 * (cos_edges[row + 1] - e0)
    if step <= SMALL_ANGLE:
        d = f1 * step
        d2 = d * d
        sin_d = d * (1.0 - d2 * _R6 * (1.0 - d2 * _R20 * (1.0 - d2 * _R42 * (1.0 - d2 * _R72))))
        cos_d = 1.0 - d2 * 0.5 * (1.0 - d2 * _R12 * (1.0 - d2 * _R30 * (1.0 - d2 * _R56 * (1.0 - d2 * _R90))))
        c = col_cos[col]
        s = col_sin[col]
        cos_p = c * cos_d - s * sin_d
        sin_p = s * cos_d + c * sin_d
    else:
        phi = (col + f1) * step
        cos_p = math.cos(phi)
        sin_p = math.sin(phi)
    sin_t = math.sqrt(max(1.0 - cos_t * cos_t, 0.0))
    a = sin_t * cos_p
    b = sin_t * sin_p
    if identity:  # exactly what the rotation gives for R = I (1 * a + 0 * b + 0 * c == a)
        return a, b, cos_t
    x = R[0] * a + R[1] * b + R[2] * cos_t
    y = R[3] * a + R[4] * b + R[5] * cos_t
    z = R[6] * a + R[7] * b + R[8] * cos_t
    return x, y, z


@_inline
def env_row(u0, marginal, m_guide, H, Gm):
    """``samplers.environment._choose_pixels``' row of ``u0`` and the offset in it (clamped)."""
    row = invert_cdf(marginal, m_guide, u0, 0, H, Gm)
    c0 = marginal[row]
    c1 = marginal[row + 1]
    f0 = min(max((u0 - c0) / max(c1 - c0, 1e-300), 0.0), 1.0)
    if row != H - 1:
        f0 = min(f0, INSIDE)
    return row, f0


@_inline
def env_col_offset(u1, row, col, conditional, W):
    """The offset of ``u1`` in column ``col`` of row ``row``'s conditional CDF (clamped)."""
    k = row * (W + 1) + col
    d0 = conditional[k]
    d1 = conditional[k + 1]
    return min(max((u1 - d0) / max(d1 - d0, 1e-300), 0.0), INSIDE)


@_inline
def sample_env(u0, u1, marginal, m_guide, conditional, c_guide, cos_edges, H, W, Gm, Gc, R, identity, col_cos, col_sin, step):
    """``samplers.environment._choose_pixels`` and ``_directions`` for one candidate (a small
    map's; :func:`draw_batch` draws a large map's).

    Returns ``(x, y, z, row, col)``: the world direction and the pixel.
    """
    row, f0 = env_row(u0, marginal, m_guide, H, Gm)
    col = invert_cdf(conditional, c_guide, u1, row, W, Gc)
    f1 = env_col_offset(u1, row, col, conditional, W)
    x, y, z = place_in_pixel(row, col, f0, f1, cos_edges, R, identity, col_cos, col_sin, step)
    return x, y, z, row, col


BATCH = 32
"""Candidates of a point whose base samples are drawn together (:func:`draw_batch`)."""

BATCH_PIXELS = 1 << 15
"""Fewest pixels of an environment map whose samples the engine draws in batches
(:func:`draw_batch`, :func:`draw_product_batch`); a smaller map's tables stay in cache, where
batches only add work."""


@_inline
def numbers(c, seq_kind, halton_table, shift0, shift1, h0, h1):
    """The two numbers of counter ``c`` of a point: its Halton point (shifts ``shift0``,
    ``shift1``) or its random-stream numbers (point hashes ``h0``, ``h1``)."""
    if seq_kind == HALTON:
        return frac_sum(halton(c, 0, halton_table), shift0), frac_sum(halton(c, 1, halton_table), shift1)
    return hash_unit(h0, c), hash_unit(h1, c)


@_inline
def map_number(u0, fraction):
    """A mixture's first number ``u0 < fraction`` rescaled for its map technique."""
    return clamp(u0 / (fraction if fraction > 1e-300 else 1e-300), 0.0, MIX_TOP)


@_inline
def cosine_number(u0, fraction):
    """A mixture's first number ``u0 >= fraction`` rescaled for its cosine half."""
    rest = 1.0 - fraction
    return clamp((u0 - fraction) / (rest if rest > 1e-300 else 1e-300), 0.0, MIX_TOP)


@_jit
def draw_batch(j0, j1, start, seq_kind, halton_table, shift0, shift1, h0, h1, samp_kind, fraction, nx, ny, nz,
               marginal, m_guide, conditional, c_guide, cos_edges, pixel_pdf, rgb, shape, R, identity, col_cos, col_sin, step, bf, bi):
    """The numbers of candidates ``j0`` to ``j1`` of a point (counters ``start + j``) and their
    base samples from a large map's environment sampler, alone or in a mixture with the cosine
    sampler (:func:`sample_env`, or the cosine half's direction), with the pixel's pdf and
    radiance, stage by stage over all of them: the guide cells and search steps of the
    conditional CDFs and the pixels' records of different candidates are independent loads, so
    the core waits for their cache misses together instead of one after the other. The map
    technique's candidates are listed (``bi[:, 3]``, the cosine half's in ``bi[:, 4]``), so that
    no stage branches on the technique. The search takes up to ``steps_c`` steps (enough for the
    widest guide cell), until every bracket has closed: a step on a closed bracket leaves it as
    it is, so the bin is :func:`invert_cdf`'s. Compiled on its own, not inlined: one version
    for every kind of loop that calls it (a call per 32 candidates).

    Writes ``bf[j - j0]``: (u0, u1, f0, x, y, z, pdf of the map technique, the pixel's r, g,
    k, the cosine half's local z) float64, and ``bi[j - j0]``: (row, col, scratch, index of
    the m-th candidate of the map technique, of the m-th of the cosine half) int64.
    """
    H, W, Gm, Gc, steps_c = shape[0], shape[1], shape[2], shape[3], shape[5]
    n = j1 - j0
    n_map = 0
    n_open = 0  # brackets not yet closed
    for j in range(j0, j1):
        k = j - j0
        c = start + j
        u0, u1 = numbers(c, seq_kind, halton_table, shift0, shift1, h0, h1)
        bf[k, 0] = u0
        bf[k, 1] = u1
        if samp_kind == ENV or u0 < fraction:
            v0 = u0 if samp_kind == ENV else map_number(u0, fraction)
            row, bf[k, 2] = env_row(v0, marginal, m_guide, H, Gm)
            cell = guide_cell(u1, row, Gc)
            bi[k, 0] = row
            bi[k, 1] = c_guide[cell]
            bi[k, 2] = c_guide[cell + 1]
            n_open += bi[k, 1] < bi[k, 2]
            bi[n_map, 3] = k
            n_map += 1
        else:
            cosine_record(bf, bi, k, k - n_map, u0, u1, fraction, nx, ny, nz, R, H, W, cos_edges, col_cos, col_sin)
    for _ in range(steps_c):
        if n_open == 0:
            break
        n_open = 0
        for m in range(n_map):
            k = m if samp_kind == ENV else bi[m, 3]
            lo = bi[k, 1]
            hi = bi[k, 2]
            mid = (lo + hi + 1) >> 1
            up = conditional[bi[k, 0] * (W + 1) + mid] <= bf[k, 1]
            lo = mid if up else lo
            hi = hi if up else mid - 1
            bi[k, 1] = lo
            bi[k, 2] = hi
            n_open += lo < hi
    for m in range(n_map):
        k = m if samp_kind == ENV else bi[m, 3]
        row = bi[k, 0]
        col = bi[k, 1]
        f1 = env_col_offset(bf[k, 1], row, col, conditional, W)
        x, y, z = place_in_pixel(row, col, bf[k, 2], f1, cos_edges, R, identity, col_cos, col_sin, step)
        bf[k, 3] = x
        bf[k, 4] = y
        bf[k, 5] = z
        pixel_record(bf, k, row * W + col, pixel_pdf[row * W + col], rgb)
    for m in range(n - n_map):  # the cosine half's
        k = bi[m, 4]
        pix = bi[k, 0] * W + bi[k, 1]
        pixel_record(bf, k, pix, pixel_pdf[pix], rgb)


@_inline
def cosine_record(bf, bi, k, m, u0, u1, fraction, nx, ny, nz, R, H, W, cos_edges, col_cos, col_sin):
    """A batch's candidate ``k``, the ``m``-th of the mixture's cosine half: its direction,
    local z and environment pixel, listed in ``bi[:, 4]``."""
    x, y, z, lz = sample_cosine(cosine_number(u0, fraction), u1, nx, ny, nz)
    bf[k, 3] = x
    bf[k, 4] = y
    bf[k, 5] = z
    bf[k, 10] = lz
    bi[k, 0], bi[k, 1] = env_pixel(x, y, z, R, H, W, cos_edges, col_cos, col_sin)
    bi[m, 4] = k


@_inline
def pixel_record(bf, k, pix, pdf, rgb):
    """A batch's record of candidate ``k``'s pixel ``pix``: the map technique's pdf there and
    the pixel's radiance."""
    bf[k, 6] = pdf
    bf[k, 7] = rgb[pix, 0]
    bf[k, 8] = rgb[pix, 1]
    bf[k, 9] = rgb[pix, 2]


@_inline
def invert_table(cdf, guide, u, row, bins, buckets):
    """``samplers.product.Table.invert``: the bin, the offset in it and its width."""
    i = invert_cdf(cdf, guide, u, row, bins, buckets)
    k = row * (bins + 1) + i
    c0 = cdf[k]
    c1 = cdf[k + 1]
    return i, min(max((u - c0) / max(c1 - c0, 1e-300), 0.0), 1.0), c1 - c0


@_inline
def product_direction(r, q, i, j, f0, f1, row_start, col_start, cos_edges, H, W, R, identity, col_cos, col_sin, step):
    """The end of :func:`sample_product`: the pixel (row, col) at fine bin (i, j) of coarse cell
    (r, q) and the world direction at offsets ``f0``, ``f1`` in it. Returns ``(x, y, z, row, col)``."""
    row = min(row_start[r] + i, H - 1)
    col = min(col_start[q] + j, W - 1)
    if row != H - 1:
        f0 = min(f0, INSIDE)
    f1 = min(f1, INSIDE)
    x, y, z = place_in_pixel(row, col, f0, f1, cos_edges, R, identity, col_cos, col_sin, step)
    return x, y, z, row, col


@_inline
def sample_product(u0, u1, b, ps, cr_cdf, cr_guide, cc_cdf, cc_guide, fr_cdf, fr_guide, fc_cdf, fc_guide, row_start, col_start, bin_total, pixel_ratio,
                   cos_edges, H, W, R, identity, col_cos, col_sin, step):
    """``samplers.product.ProductSampler.sample`` for one candidate of normal bin ``b``
    (``ps``: N, Hc, Wc, bh, bw and the guide sizes of the four tables).

    Returns ``(x, y, z, row, col, pdf)``.
    """
    Hc, Wc, bh, bw = ps[1], ps[2], ps[3], ps[4]
    r, f0, p_row = invert_table(cr_cdf, cr_guide, u0, b, Hc, ps[5])
    q, f1, p_col = invert_table(cc_cdf, cc_guide, u1, b * Hc + r, Wc, ps[6])
    cell = r * Wc + q
    f0 = min(f0, INSIDE)
    f1 = min(f1, INSIDE)
    i, j = 0, 0
    if bh > 1 or bw > 1:  # (one-pixel cells: the CDF [0, 1] returns the offset unchanged)
        i, f0, _ = invert_table(fr_cdf, fr_guide, f0, cell, bh, ps[7])
        j, f1, _ = invert_table(fc_cdf, fc_guide, f1, cell * bh + i, bw, ps[8])
    x, y, z, row, col = product_direction(r, q, i, j, f0, f1, row_start, col_start, cos_edges, H, W, R, identity, col_cos, col_sin, step)
    pdf = p_row * p_col * pixel_ratio[row * W + col] if bin_total[b] > 0 else 0.0
    return x, y, z, row, col, pdf


@_jit
def draw_product_batch(j0, j1, start, seq_kind, halton_table, shift0, shift1, h0, h1, samp_kind, fraction, nx, ny, nz, b,
                       ps, cr_cdf, cr_guide, cc_cdf, cc_guide, fr_cdf, fr_guide, fc_cdf, fc_guide, row_start, col_start, bin_total, pixel_cell, pixel_ratio,
                       cos_edges, rgb, H, W, R, identity, col_cos, col_sin, step, bf, bi):
    """:func:`draw_batch` for the product sampler (alone or in a mixture with the cosine
    sampler) of a point of normal bin ``b``: :func:`sample_product`'s four table inversions,
    each a stage over the batch (a candidate's next table depends on the last one's bin, other
    candidates' do not), then the pixels' pdfs and radiance; the cosine half's pdfs
    (:func:`product_pdf`) last. The same operations per candidate as drawing it alone.

    Writes ``bf`` and ``bi`` as :func:`draw_batch` (``bf[:, 3:5]``, ``bf[:, 6]`` and
    ``bi[:, :3]`` hold the stages' partial results until the last).
    """
    Hc, Wc, bh, bw = ps[1], ps[2], ps[3], ps[4]
    n = j1 - j0
    n_map = 0
    for j in range(j0, j1):
        k = j - j0
        u0, u1 = numbers(start + j, seq_kind, halton_table, shift0, shift1, h0, h1)
        bf[k, 0] = u0
        bf[k, 1] = u1
        if samp_kind == ENV or u0 < fraction:
            v0 = u0 if samp_kind == ENV else map_number(u0, fraction)
            r, f0, p_row = invert_table(cr_cdf, cr_guide, v0, b, Hc, ps[5])
            bi[k, 0] = r
            bf[k, 2] = min(f0, INSIDE)
            bf[k, 3] = p_row
            bi[n_map, 3] = k
            n_map += 1
        else:
            cosine_record(bf, bi, k, k - n_map, u0, u1, fraction, nx, ny, nz, R, H, W, cos_edges, col_cos, col_sin)
    for m in range(n_map):
        k = m if samp_kind == ENV else bi[m, 3]
        q, f1, p_col = invert_table(cc_cdf, cc_guide, bf[k, 1], b * Hc + bi[k, 0], Wc, ps[6])
        bi[k, 1] = q
        bf[k, 6] = min(f1, INSIDE)
        bf[k, 4] = p_col
    fine = bh > 1 or bw > 1  # (one-pixel cells: the CDF [0, 1] returns the offset unchanged)
    if fine:
        for m in range(n_map):
            k = m if samp_kind == ENV else bi[m, 3]
            cell = bi[k, 0] * Wc + bi[k, 1]
            i, bf[k, 2], _ = invert_table(fr_cdf, fr_guide, bf[k, 2], cell, bh, ps[7])
            bi[k, 2] = i
    for m in range(n_map):
        k = m if samp_kind == ENV else bi[m, 3]
        r, q = bi[k, 0], bi[k, 1]
        f0, f1 = bf[k, 2], bf[k, 6]
        i, j = 0, 0
        if fine:
            i = bi[k, 2]
            j, f1, _ = invert_table(fc_cdf, fc_guide, f1, (r * Wc + q) * bh + i, bw, ps[8])
        x, y, z, row, col = product_direction(r, q, i, j, f0, f1, row_start, col_start, cos_edges, H, W, R, identity, col_cos, col_sin, step)
        pix = row * W + col
        pixel_record(bf, k, pix, bf[k, 3] * bf[k, 4] * pixel_ratio[pix] if bin_total[b] > 0 else 0.0, rgb)
        bf[k, 3] = x
        bf[k, 4] = y
        bf[k, 5] = z
        bi[k, 0] = row
        bi[k, 1] = col
    for m in range(n - n_map):  # the cosine half's
        k = bi[m, 4]
        pix = bi[k, 0] * W + bi[k, 1]
        pixel_record(bf, k, pix, product_pdf(b, pix, ps, cr_cdf, cc_cdf, bin_total, pixel_cell, pixel_ratio), rgb)


@_inline
def product_pdf(b, pixel, ps, cr_cdf, cc_cdf, bin_total, pixel_cell, pixel_ratio):
    """``samplers.product._pdf_at``: the product pdf of a direction in ``pixel`` for bin ``b``."""
    if not bin_total[b] > 0:
        return 0.0
    Hc, Wc = ps[1], ps[2]
    cell = pixel_cell[pixel]
    r = cell // Wc
    q = cell - r * Wc
    k = b * (Hc + 1) + r
    m = (b * Hc + r) * (Wc + 1) + q
    return (cr_cdf[k + 1] - cr_cdf[k]) * (cc_cdf[m + 1] - cc_cdf[m]) * pixel_ratio[pixel]


HALF_PI = 0.5 * math.pi
_S1, _S3, _S5, _S7, _S9, _S11, _S13, _S15 = ((-1.0) ** k / math.factorial(2 * k + 1) for k in range(8))
_C0, _C2, _C4, _C6, _C8, _C10, _C12, _C14, _C16 = ((-1.0) ** k / math.factorial(2 * k) for k in range(9))


@_inline
def turn_cos_sin(u):
    """``(cos, sin)`` of the angle ``2 pi u`` for ``u`` in [0, 1), within 1e-15 of libm's
    ``cos(2 pi u)`` (whose own argument is rounded to that), in about half its time: the
    quadrant and the nearer end of it from ``4 u`` (exact), then Taylor polynomials on
    [0, pi / 4] (terms to d^15 and d^16: truncation below 1e-16), with no branch on the quadrant."""
    t = 4.0 * u
    k = int(t)
    f = t - k
    upper = f > 0.5
    d = (1.0 - f if upper else f) * HALF_PI  # 1 - f is exact for f in [0.5, 1)
    d2 = d * d
    d4 = d2 * d2
    d8 = d4 * d4
    s = d * (((_S1 + d2 * _S3) + d4 * (_S5 + d2 * _S7)) + d8 * ((_S9 + d2 * _S11) + d4 * (_S13 + d2 * _S15)))
    c = ((_C0 + d2 * _C2) + d4 * (_C4 + d2 * _C6)) + d8 * (((_C8 + d2 * _C10) + d4 * (_C12 + d2 * _C14)) + d8 * _C16)
    cq = s if upper else c  # cos and sin of the angle within its quadrant
    sq = c if upper else s
    odd = (k & 1) == 1  # quadrants 1 and 3 swap them; 1 and 2 negate the cosine, 2 and 3 the sine
    x = sq if odd else cq
    y = cq if odd else sq
    return x * (1.0 - 2.0 * (((k + 1) >> 1) & 1)), y * (1.0 - 2.0 * ((k >> 1) & 1))


@_inline
def sample_cosine(u0, u1, nx, ny, nz):
    """``warp.square_to_cosine_hemisphere`` then ``warp.to_world``: ``(x, y, z, local cos)``
    (the azimuth's cosine and sine from :func:`turn_cos_sin`)."""
    r = math.sqrt(u0)
    s = 1.0 - u0
    lz = math.sqrt(s if s > 0.0 else 0.0)
    cos_p, sin_p = turn_cos_sin(u1)
    lx = r * cos_p
    ly = r * sin_p
    sign = 1.0 if nz >= 0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    sx, sy, sz = 1.0 + sign * nx * nx * a, sign * b, -sign * nx
    tx, ty, tz = b, sign + ny * ny * a, -ny
    x = lx * sx + ly * tx + lz * nx
    y = lx * sy + ly * ty + lz * ny
    z = lx * sz + ly * tz + lz * nz
    return x, y, z, lz


@_inline
def cosine_weight(x, y, z, nx, ny, nz, pdf):
    """``samplers.record.cosine_weight``: ``cos / pdf``, 0 outside the support."""
    cos = x * nx + y * ny + z * nz
    if cos > 0 and pdf > 0:
        return cos / pdf
    return 0.0


@_inline
def halton(c, dim, table):
    """The radical inverse of counter ``c`` in base 2 (dim 0) or 3 (dim 1): from ``table``
    (HaltonSequence's own values) below its length, else computed the same way."""
    if c < table.shape[0]:
        return table[c, dim]
    return radical_inverse(c, 2) if dim == 0 else radical_inverse(c, 3)


@_inline
def map_angles(x, y, z, R):
    """theta and phi of a world direction in the environment map's frame
    (``warp.direction_to_spherical(env.to_map(wi))``)."""
    mx, my, mz = to_map(x, y, z, R)
    theta = math.acos(clamp(mz, -1.0, 1.0))
    phi = math.atan2(my, mx)
    if phi < 0:
        phi += TWO_PI
    if phi >= TWO_PI:
        phi = 0.0
    return theta, phi


@_inline
def map_pixel(slot, level, env_row, env_col, theta, phi, pixels_per_slot, heights, offsets, row_terms, col_cells, nested):
    """``AffinityMap.pixels`` at ``level`` when some level is finer than the environment map:
    from the environment pixel where the level's cells are unions of pixels (``nested``), else
    from the map-frame angles. (With every level nested the callers index ``row_terms``,
    ``offset + cell row * 2h`` per environment row, and ``col_cells`` directly.)"""
    if nested[level]:
        return slot * pixels_per_slot + row_terms[level, env_row] + col_cells[level, env_col]
    h = heights[level]
    row = clamp(int(theta * (h / math.pi)), 0, h - 1)
    col = clamp(int(phi * (2 * h / TWO_PI)), 0, 2 * h - 1)
    return slot * pixels_per_slot + offsets[level] + row * (2 * h) + col


@_inline
def efficient_terms(stats, g, cost, prior):
    """``EfficiencyRule.accept``'s per-point terms from the point's sums: ``(scale, prior M2,
    1 / sum u_pred^2 / a)``; scale 0 means a = 1 everywhere."""
    scale = 0.0
    n = stats[g, 0]
    n1 = n if n > 1.0 else 1.0
    m2 = stats[g, 2] / n1
    mean = stats[g, 1] / n1
    var = m2 - mean * mean
    if m2 <= 0 and n > 0:
        m2 = 1.0
        var = 1.0
    if var > 0:
        scale = math.sqrt(cost / (var if var > 1e-300 else 1e-300))
    mp = stats[g, 3]
    return scale, prior * m2, 1.0 / (mp if mp > 1e-300 else 1e-300)


@_inline
def efficient_acceptance(cells, q, epoch, scale, prior_m2, inv_pred, total_w, unseen, prior, floor_):
    """``samplers.affinity._efficient_acceptance`` of map record ``q`` (``scale > 0``;
    ``unseen``: ``1 / v - 1`` of the point's visible share v, the same every candidate of a round)."""
    s2 = 0.0
    t = 0.0
    share = 0.0
    if cells[q, 0] == epoch:
        s2 = cells[q, 1]
        t = cells[q, 2]
        share = cells[q, 3] * inv_pred
    rho = (share * total_w + prior) / (t + prior)
    if rho > BRIGHT_CELL:  # (else the clamp is 0 and rho stays exactly what it is)
        rho = rho * (1.0 + unseen * clamp(1.0 - BRIGHT_CELL / rho, 0.0, 1.0))
    a = scale * math.sqrt((s2 + prior_m2 * rho) / (t + prior))
    guard = share * share
    guard = guard * guard
    guard = guard * guard
    if guard > a:
        a = guard
    return clamp(a, floor_, 1.0)


@_inline
def group_factor(gcells, qg, epoch, vbar, lam):
    """``samplers.affinity.group_factor``: the group's visibility in the cell over its mean, its
    rays counted lam times each and shrunk to 1 by ``SHARE_KAPPA`` pseudo-rays."""
    svw = 0.0
    sw = 0.0
    if gcells[qg, 0] == epoch:
        svw = gcells[qg, 1]
        sw = gcells[qg, 2]
    return (lam * svw + SHARE_KAPPA * vbar) / ((lam * sw + SHARE_KAPPA) * vbar)


@_inline
def open_group_record(gcells, gcurrent, sg, qg):
    """Clear record ``qg`` of group ``sg``'s map if it is from an earlier gather (epoch)."""
    if gcells[qg, 0] != gcurrent[sg]:
        gcells[qg, 1] = 0.0
        gcells[qg, 2] = 0.0
        gcells[qg, 3] = 0.0
        gcells[qg, 4] = 0.0
        gcells[qg, 0] = gcurrent[sg]


@_inline
def mark_lit(gcells, gcurrent, sg, base, local, h):
    """``EfficiencyRule._mark_lit`` of one ray: flag the cells within ``LIT_REACH`` of cell
    ``local`` in group ``sg``'s map (records from ``base``) with 1, and the cell itself with 2 (its
    neighbourhood is marked: a later lit ray there changes nothing); rows stop at the poles,
    columns wrap."""
    row = local // (2 * h)
    col = local - row * (2 * h)
    for dr in range(-LIT_REACH, LIT_REACH + 1):
        rr = row + dr
        if rr < 0 or rr >= h:
            continue
        for dc in range(-LIT_REACH, LIT_REACH + 1):
            cc = (col + dc) % (2 * h)
            qg = base + rr * (2 * h) + cc
            open_group_record(gcells, gcurrent, sg, qg)
            if gcells[qg, 3] == 0.0:
                gcells[qg, 3] = 1.0
    gcells[base + local, 3] = 2.0


@_inline
def add_to_group(gcells, gtot, gcurrent, sg, qg, v, w):
    """Add a ray's visibility ``v`` with weight ``w`` to record ``qg`` of group ``sg``'s map and to its totals."""
    open_group_record(gcells, gcurrent, sg, qg)
    gcells[qg, 1] += v * w
    gcells[qg, 2] += w
    gtot[sg, 0] += v * w
    gtot[sg, 1] += w


@_inline
def ray_to_group(gcells, gtot, gcurrent, g, q, share, v, inv_a, got, want, pixels_per_slot, h):
    """A ray of slot ``g`` (its record ``q`` in the slot's map) into its share group's map: its
    visibility ``v`` weighted ``inv_a``, and the lit (:func:`mark_lit`) or black mark of its cell."""
    sg = g // share
    local = q - g * pixels_per_slot
    qg = sg * pixels_per_slot + local
    add_to_group(gcells, gtot, gcurrent, sg, qg, v, inv_a)
    if got > 0 and gcells[qg, 3] != 2.0:  # (2: this cell's neighbourhood is marked already)
        mark_lit(gcells, gcurrent, sg, sg * pixels_per_slot, local, h)
    elif got <= 0 and want > 0:
        gcells[qg, 4] = 1.0  # a ray of the group came back black here


@_inline
def map_layout(heights, nested):
    """Whether some level is finer than the environment map (cells from the angles), and the
    records of one slot's map."""
    fine_levels = False
    pixels_per_slot = 0
    for level in range(heights.shape[0]):
        fine_levels = fine_levels or not nested[level]
        pixels_per_slot += 2 * heights[level] * heights[level]
    return fine_levels, pixels_per_slot


@_inline
def map_record(g, level, er, ec, theta, phi, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested):
    """Slot ``g``'s record at ``level`` of a direction in environment pixel (er, ec): from the
    integer tables when every level is nested, else :func:`map_pixel`."""
    if fine_levels:
        return map_pixel(g, level, er, ec, theta, phi, pixels_per_slot, heights, offsets, row_terms, col_cells, nested)
    return g * pixels_per_slot + row_terms[level, er] + col_cells[level, ec]


@_inline
def ratio(got, want):
    """``samplers.affinity.ratio_of``: returned over predicted luminance (1 for light where none
    was predicted, 0 for none)."""
    if want > 0:
        return got / want
    return 1.0 if got > 0 else 0.0


@_inline
def visibility(got, want):
    """The ray's visibility for the efficient rule: :func:`ratio`, at most 1."""
    v = ratio(got, want)
    return 1.0 if v > 1.0 else v


@_inline
def luminance(r, g, b):
    return r * LUM_R + g * LUM_G + b * LUM_B


@_inline
def returned(r, hit, emissive, face_radiance, ray_Le, ray_w):
    """Ray ``r``'s radiance (float32 x 3) and its weight in the sums (0 when a black occluder
    stopped it), from its Embree answer ``hit`` (see :func:`update_round`)."""
    w = ray_w[r]
    if emissive:
        if hit[r] >= 0:
            return face_radiance[hit[r], 0], face_radiance[hit[r], 1], face_radiance[hit[r], 2], w
        return ray_Le[r, 0], ray_Le[r, 1], ray_Le[r, 2], w
    return ray_Le[r, 0], ray_Le[r, 1], ray_Le[r, 2], (0.0 if hit[r] == 0 else w)


@_inline
def ray_record(r, g, ray_wi, ray_er, ray_ec, R, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested):
    """Ray ``r``'s record in slot ``g``'s map (level 0)."""
    theta, phi = 0.0, 0.0
    if fine_levels:
        theta, phi = map_angles(ray_wi[r, 0], ray_wi[r, 1], ray_wi[r, 2], R)
    return map_record(g, 0, ray_er[r], ray_ec[r], theta, phi, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested)


@_inline
def ray_feedback(r, g, hit, emissive, face_radiance, ray_Le, ray_w, ray_wi, ray_er, ray_ec, R, fine_levels, pixels_per_slot, heights, offsets, row_terms,
                 col_cells, nested):
    """Ray ``r``'s returned and predicted luminance and its record in slot ``g``'s map (for the
    passes that fold a round's rays into the maps after the settle check)."""
    L0, L1, L2, value_w = returned(r, hit, emissive, face_radiance, ray_Le, ray_w)
    got = luminance(np.float64(L0), np.float64(L1), np.float64(L2)) if value_w > 0 else 0.0
    want = luminance(np.float64(ray_Le[r, 0]), np.float64(ray_Le[r, 1]), np.float64(ray_Le[r, 2]))
    return got, want, ray_record(r, g, ray_wi, ray_er, ray_ec, R, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested)


@_inline
def at_settle_check(stats, g, counted, settle_after):
    """Whether slot ``g``'s round (its ``counted`` candidates, before they are added to its
    statistics) is the one in which it reaches ``settle_after`` candidates (its settle check)."""
    return settle_after >= 0 and stats[g, 0] < settle_after and stats[g, 0] + counted[g] >= settle_after


@_inline
def add_to_cells(cells, q, epoch, u, u_pred, inv_a, black):
    """Add a ray's ``u^2 / a``, ``1 / a`` and ``u_pred^2 / a`` to record ``q`` of its point's map
    (emptied first when it is from an earlier gather); ``black``: flag it black (sharing)."""
    if cells[q, 0] != epoch:
        cells[q, 1] = 0.0
        cells[q, 2] = 0.0
        cells[q, 3] = 0.0
        cells[q, 4] = 0.0
        cells[q, 0] = epoch
    if black:
        cells[q, 4] = 1.0  # the point's own ray came back black here
    cells[q, 1] += u * u * inv_a
    cells[q, 2] += inv_a
    cells[q, 3] += u_pred * u_pred * inv_a


@_jit
def draw_round(
    points, active, K, budget, goal, limit, done, n_traced, normals, origins, ids,
    seq_kind, keys, halton_table, samp_kind, fraction,
    marginal, m_guide, conditional, c_guide, cos_edges, pixel_pdf, shape, R, rgb, col_cos, col_sin,
    point_bin, ps, cr_cdf, cr_guide, cc_cdf, cc_guide, fr_cdf, fr_guide, fc_cdf, fc_guide, row_start, col_start, bin_total, pixel_cell, pixel_ratio,
    rule_kind, current, cells, stats, rule_f, heights, offsets, a_min, row_terms, col_cells, nested,
    share, share_w, gcells, gtot, gcurrent,
    ray_slot, ray_o, ray_d, ray_wi, ray_er, ray_ec, ray_w, ray_bw, ray_a, ray_Le, counted, first_ray, skip_dark, bf, bi,
):
    """One round of K candidates for every active slot of a group: numbers, base sample,
    support test, acceptance, roulette, and append of the kept rays.

    Args:
        points: (G,) int64 global point ids of the group's slots; active: (G,) bool.
        K: candidates per slot this round; budget: :data:`CANDIDATES` or :data:`TRACED`.
        goal: (P,) int64 candidates (or traced rays) to reach; limit: (P,) int64 candidate cap.
        done: (P,) int64 candidates drawn so far (indexes the sequences); n_traced: (P,)
            int64 rays traced so far.
        normals: (P, 3) float64; origins: (P, 3) float32 offset ray origins; ids: (P,) int64 the
            points' ids, which key their numbers (their indices, but in a reordered gather).
        seq_kind, keys: numbers; ``keys`` (3,) int64: the direction keys of dims 0 and 1
            (stream 0 of the Halton shifts, or stream 1 of random numbers), then the roulette
            key (stream 8); see ``sequences.hash_uniform``. halton_table: (n, 2) float64
            radical inverses in bases 2 and 3 of the counters below n.
        samp_kind, fraction, marginal .. col_sin: the base sampler (its tables, float64/int32;
            col_cos, col_sin: (W,) float64 cos and sin of every column's first phi).
        point_bin .. pixel_ratio: the product sampler's tables when it is the map technique
            (:data:`ENV`, or the environment half of :data:`MIXTURE`) instead of the environment
            sampler; all None otherwise (Numba then compiles a version without them)
            (``samplers.product.ProductTables``; ps: (9,) int64 N, Hc, Wc, bh, bw and the guide
            sizes of the coarse-row, coarse-column, fine-row and fine-column tables; point_bin:
            (P,) int64 every point's normal bin).
        rule_kind: the acceptance rule; current: (G,) float64 epoch of each slot's map;
            cells: (G * pixels, 5) float64 map records (epoch, then the channels: ``sum r w``,
            ``sum w``, and the efficient rule's ``sum u_pred^2 w`` and, with sharing, 1 where a
            ray of the point came back black); a record whose epoch is not its slot's is empty;
            stats: (G, STATS) float64 per-slot sums of the efficient rule (candidates, u / a,
            u^2 / a, u_pred^2 / a, 1 / a), then its count of dimmed rays, whether it is settled,
            the sum v / a of its rays' visibility, and the sum 1 - a of its candidates' rejection
            chances (``samplers.affinity.EfficiencyRule``);
            rule_f: (7,) float64 (prior, tol, floor, cost, candidates after which a point that has
            seen no dimmed ray settles (negative: never), candidates after which a point saving
            too few rays settles (negative: never), and the fewest expected rejections per
            candidate that keep it adapting); heights, offsets, a_min: (levels,) the pyramid
            (one level for the efficient rule); row_terms, col_cells: (levels, H) and
            (levels, W) int64: ``offset + cell row * 2h`` of every environment row and the cell
            column of every column (``affinity_map.cell_tables``), nested:
            (levels,) bool whether a level's cells are unions of pixels
            (``affinity_map.cell_tables``).
        share, share_w, gcells, gtot, gcurrent: shared learning of the efficient rule
            (``samplers.affinity.EfficiencyRule``), all None without it (Numba then compiles a
            version without its branches): points per share group S, (P,)
            float64 every point's weight lambda of its group's evidence, the groups' maps
            ((G / S) * pixels, 5) float64 records (epoch, ``sum v / a``, ``sum 1 / a`` of the
            visibility v of their points' rays, 1 within ``LIT_REACH`` cells of a ray that
            returned light, 1 where a ray came back black), (G / S, 2) float64 the groups' totals of the
            same, (G / S,) float64 epochs.
        ray_*: output buffers of at least (active slots) x K rays (slot, origin, float32
            direction, environment pixel row and column, weight ``bw / a``, base weight ``bw``,
            acceptance, predicted radiance).
        counted: (G,) int64 output, candidates counted this round per slot; first_ray: (G,)
            int64 output, the buffer index of the slot's candidate 0 (-1: not traced).
        skip_dark: whether a candidate toward a black pixel is counted without a ray (no
            emitting mesh: its value is 0 whatever it hits; ``estimator.dark_rays``).
        bf, bi: (BATCH, 11) float64 and (BATCH, 5) int64 scratch of :func:`draw_batch` (or
            :func:`draw_product_batch`), which then draws the samples of the map technique and
            the mixture's cosine half in batches; arrays of no rows to draw them one by one, as
            for a map of fewer than :data:`BATCH_PIXELS` pixels (a flag, not a type: one
            compiled version for maps of every size).

    Returns:
        Rays written to the buffers; -1 if an acceptance is not in (0, 1] (NaN included).
    """
    G = points.shape[0]
    H, W, Gm, Gc = shape[0], shape[1], shape[2], shape[3]
    batched = bf.shape[0] > 0
    step = TWO_PI / W
    identity = R[0] == 1.0 and R[4] == 1.0 and R[8] == 1.0 and R[1] == 0.0 and R[2] == 0.0 and R[3] == 0.0 and R[5] == 0.0 and R[6] == 0.0 and R[7] == 0.0
    n_rays = 0
    prior, floor_, cost = rule_f[0], rule_f[2], rule_f[3]
    levels = heights.shape[0]
    fine_levels, pixels_per_slot = map_layout(heights, nested)
    for g in range(G):
        counted[g] = 0
        first_ray[g] = -1
        if not active[g]:
            continue
        p = points[g]
        nx, ny, nz = normals[p, 0], normals[p, 1], normals[p, 2]
        ox, oy, oz = origins[p, 0], origins[p, 1], origins[p, 2]
        start = done[p]
        b = 0
        if ps is not None:
            b = point_bin[p]
        # Per-point numbers: Halton shifts (dims 0, 1) or random-stream point hashes.
        pid = ids[p]  # the point's own id: its numbers do not depend on the order of the gather
        h0 = hash32(pid ^ keys[0])
        h1 = hash32(pid ^ keys[1])
        hr = hash32(pid ^ keys[2])
        shift0 = hash_unit(h0, 0)
        shift1 = hash_unit(h1, 0)
        # Efficient rule: the point's statistics before the round.
        scale = 0.0
        prior_m2 = 0.0
        inv_pred = 0.0
        a_empty = 1.0
        lam = 0.0
        vbar = 1.0
        sg = 0
        if rule_kind == EFFICIENT:
            scale, prior_m2, inv_pred = efficient_terms(stats, g, cost, prior)
            # The group's evidence: its mean visibility, and the point's weight of it.
            if gcells is not None:
                sg = g // share
                lam = share_w[p]
                if lam > 0 and gtot[sg, 1] > 0 and gtot[sg, 0] > 0:
                    vbar = gtot[sg, 0] / gtot[sg, 1]
                else:
                    lam = 0.0
            # Without sharing, every cell's weight sum t is at most the point's total (positive
            # terms, monotone rounding) and its s2 and share at least 0 (so rho >= prior / (total +
            # prior)), so a >= scale sqrt(prior_m2 prior) / (total + prior) (a margin covers
            # rounding): when that is >= 1 every acceptance of the round is exactly 1 (no map
            # lookup needed). With sharing a black cell may still be rejected.
            total_w = stats[g, 4]
            mp = stats[g, 3]
            unseen = 1.0 / clamp(stats[g, 2] / (mp if mp > 1e-300 else 1e-300), MIN_VISIBLE, 1.0) - 1.0
            if scale > 0 and gcells is None and scale * math.sqrt((1.0 - 1e-9) * prior_m2 * prior) / (total_w + prior) >= 1.0:
                scale = 0.0
            if stats[g, SETTLED] > 0:  # settled: it no longer adapts (a = 1)
                scale = 0.0
            if scale > 0 and gcells is None:
                # efficient_acceptance of an empty record (s2 = t = share = 0, so rho = 1 and no
                # guard), the same operations: bit for bit.
                a_empty = clamp(scale * math.sqrt(prior_m2 / prior), floor_, 1.0)
        if budget == CANDIDATES:
            remaining = goal[p] - start
            k_max = K if K < remaining else remaining
        else:
            remaining = goal[p] - n_traced[p]
            cap = limit[p] - start
            k_max = K if K < cap else cap
        kept = 0
        n_counted = 0
        saved = 0.0  # sum of 1 - a over the round's candidates that met the rule
        last_q, last_a = -1, 1.0  # the record of the slot's last acceptance this round, and that acceptance
        for j in range(k_max):
            if budget == TRACED and kept >= remaining:
                break
            n_counted += 1
            c = start + j
            if batched:  # a large map's numbers and samples: from draw_batch
                b_j = j % BATCH
                if b_j == 0:  # the numbers and samples of the next BATCH candidates
                    if ps is not None:
                        draw_product_batch(
                            j, min(j + BATCH, k_max), start, seq_kind, halton_table, shift0, shift1, h0, h1, samp_kind, fraction, nx, ny, nz, b, ps,
                            cr_cdf, cr_guide, cc_cdf, cc_guide, fr_cdf, fr_guide, fc_cdf, fc_guide, row_start, col_start, bin_total, pixel_cell, pixel_ratio,
                            cos_edges, rgb, H, W, R, identity, col_cos, col_sin, step, bf, bi,
                        )
                    else:
                        draw_batch(
                            j, min(j + BATCH, k_max), start, seq_kind, halton_table, shift0, shift1, h0, h1, samp_kind, fraction, nx, ny, nz,
                            marginal, m_guide, conditional, c_guide, cos_edges, pixel_pdf, rgb, shape, R, identity, col_cos, col_sin, step, bf, bi,
                        )
                u0 = bf[b_j, 0]
                u1 = bf[b_j, 1]
            else:
                u0, u1 = numbers(c, seq_kind, halton_table, shift0, shift1, h0, h1)
            # Base sample; (er, ec) is the environment pixel of the direction. The map technique
            # (environment or product sampler) is written once for ENV and for MIXTURE's map half.
            if samp_kind == COSINE:
                x, y, z, lz = sample_cosine(u0, u1, nx, ny, nz)
                bw = math.pi if lz > 0 else 0.0
                er, ec = -1, -1
            else:
                mapped = samp_kind == ENV or u0 < fraction
                lz = 0.0
                if batched:  # draw_batch's sample, of either technique
                    x, y, z, pa, lz = bf[b_j, 3], bf[b_j, 4], bf[b_j, 5], bf[b_j, 6], bf[b_j, 10]
                    er, ec = bi[b_j, 0], bi[b_j, 1]
                elif mapped:
                    v0 = u0 if samp_kind == ENV else map_number(u0, fraction)
                    if ps is not None:
                        x, y, z, er, ec, pa = sample_product(
                            v0, u1, b, ps, cr_cdf, cr_guide, cc_cdf, cc_guide, fr_cdf, fr_guide, fc_cdf, fc_guide, row_start, col_start, bin_total, pixel_ratio,
                            cos_edges, H, W, R, identity, col_cos, col_sin, step,
                        )
                    else:
                        x, y, z, er, ec = sample_env(v0, u1, marginal, m_guide, conditional, c_guide, cos_edges, H, W, Gm, Gc, R, identity, col_cos, col_sin, step)
                        pa = pixel_pdf[er * W + ec]
                else:  # MIXTURE's cosine half
                    x, y, z, lz = sample_cosine(cosine_number(u0, fraction), u1, nx, ny, nz)
                    er, ec = env_pixel(x, y, z, R, H, W, cos_edges, col_cos, col_sin)
                    if ps is not None:
                        pa = product_pdf(b, er * W + ec, ps, cr_cdf, cc_cdf, bin_total, pixel_cell, pixel_ratio)
                    else:
                        pa = pixel_pdf[er * W + ec]
                if samp_kind == ENV:
                    cos = x * nx + y * ny + z * nz
                    bw = cos / pa if (cos > 0 and pa > 0) else 0.0
                else:
                    if mapped:
                        cs = x * nx + y * ny + z * nz
                        pb = (cs if cs > 0.0 else 0.0) * INV_PI
                    else:
                        pb = (lz if lz > 0.0 else 0.0) * INV_PI
                    pdf = fraction * pa + (1.0 - fraction) * pb
                    bw = cosine_weight(x, y, z, nx, ny, nz, pdf)
            if bw <= 0:
                continue  # outside the BSDF support (or nothing to sample): counted, not traced
            if er < 0:
                er, ec = env_pixel(x, y, z, R, H, W, cos_edges, col_cos, col_sin)
            pix = er * W + ec
            if batched:  # (draw_batch's)
                L0, L1, L2 = np.float32(bf[b_j, 7]), np.float32(bf[b_j, 8]), np.float32(bf[b_j, 9])
            else:
                L0, L1, L2 = rgb[pix, 0], rgb[pix, 1], rgb[pix, 2]
            if skip_dark and L0 == 0 and L1 == 0 and L2 == 0:
                continue  # value 0 whatever it hits: counted, not traced
            theta, phi = 0.0, 0.0
            if fine_levels:
                theta, phi = map_angles(x, y, z, R)
            # Acceptance from the map as it was before the round.
            a = 1.0
            if rule_kind == EFFICIENT:
                if scale > 0:
                    q = map_record(g, 0, er, ec, theta, phi, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested)
                    if q == last_q:  # the maps change only between rounds: the same acceptance
                        a = last_a
                    elif gcells is None and cells[q, 0] != current[g]:
                        a = a_empty  # a cell with no ray yet: the point's one value this round
                    else:
                        pm2 = prior_m2
                        qg = 0
                        if gcells is not None:
                            qg = sg * pixels_per_slot + q - g * pixels_per_slot
                            if lam > 0:
                                pm2 = prior_m2 * group_factor(gcells, qg, gcurrent[sg], vbar, lam)
                        a = efficient_acceptance(cells, q, current[g], scale, pm2, inv_pred, total_w, unseen, prior, floor_)
                        if gcells is not None and gcells[qg, 0] == gcurrent[sg] and gcells[qg, 4] > 0 and not gcells[qg, 3] > 0:
                            # Black for the group here, and no light of the group near.
                            if cells[q, 0] == current[g] and cells[q, 4] > 0:
                                a = min(a, DARK_ACCEPTANCE)  # black for the point itself
                            else:
                                a = min(a, GROUP_DARK_ACCEPTANCE)
                        last_q, last_a = q, a
            elif rule_kind == PAPER:
                for level in range(levels):
                    q = map_record(g, level, er, ec, theta, phi, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested)
                    if cells[q, 0] == current[g]:
                        den = cells[q, 2] + prior
                        a_t = (cells[q, 1] + prior) / (den if den > 1e-300 else 1e-300)
                        if a_t > 1.0:
                            a_t = 1.0
                        a = a_min[level] + a_t * (1.0 - a_min[level])
                        break
                if a < MIN_AFFINITY:
                    a = MIN_AFFINITY
            if rule_kind != NO_RULE:
                if not (a > 0.0 and a <= 1.0):  # also catches NaN
                    return -1
                saved += 1.0 - a
                if a < 1.0 and not (hash_unit(hr, c) < a):  # xi < 1 always: no uniform needed at a = 1
                    continue
            # Kept: append the ray.
            if j == 0:
                first_ray[g] = n_rays
            ray_slot[n_rays] = g
            ray_o[n_rays, 0] = ox
            ray_o[n_rays, 1] = oy
            ray_o[n_rays, 2] = oz
            ray_d[n_rays, 0] = np.float32(x)
            ray_d[n_rays, 1] = np.float32(y)
            ray_d[n_rays, 2] = np.float32(z)
            if rule_kind != NO_RULE:  # what only the rule's update reads
                if fine_levels:
                    ray_wi[n_rays, 0] = x
                    ray_wi[n_rays, 1] = y
                    ray_wi[n_rays, 2] = z
                ray_er[n_rays] = er
                ray_ec[n_rays] = ec
                ray_bw[n_rays] = bw
                ray_a[n_rays] = a
            ray_w[n_rays] = bw / a
            ray_Le[n_rays, 0] = L0
            ray_Le[n_rays, 1] = L1
            ray_Le[n_rays, 2] = L2
            n_rays += 1
            kept += 1
        counted[g] = n_counted
        if rule_kind == EFFICIENT:
            stats[g, SAVED] += saved
    return n_rays


@_jit
def update_round(
    points, active, budget, goal, limit, n_rays, hit, emissive, face_radiance,
    ray_slot, ray_wi, ray_er, ray_ec, ray_w, ray_bw, ray_a, ray_Le, counted, first_ray,
    count, shift, sum1, sum2, n_traced, done,
    rule_kind, current, cells, stats, rule_f, heights, offsets, row_terms, col_cells, nested, R, traced_buffer, check, deferred,
    share, gcells, gtot, gcurrent, pilot,
):
    """Fold one round's trace into the moments, the traced counts and the rule's state.

    Args:
        points: (G,) int64; active: (G,) bool, updated here; budget, goal, limit: as in
            :func:`draw_round`; n_rays: rays in the buffers; hit: (n,) int32 Embree answers
            (OCCLUDED: 0 hit, -1 free; INTERSECT: the primitive id or -1); emissive: whether
            ``hit`` holds primitive ids; face_radiance: (F, 3) float32.
        ray_*, counted, first_ray: from :func:`draw_round`.
        count, shift, sum1, sum2: (P,) int64 and (P, 3) float64 moments (``gather._Moments``).
        n_traced, done: (P,) int64 totals, advanced here.
        rule_kind .. nested: the rule's state, as in :func:`draw_round`; R: (9,) float64
            the map-to-world rotation; traced_buffer, check: (G,) int64 scratch; deferred: (G,)
            bool scratch; share .. gcurrent:
            the groups' shared maps, as in :func:`draw_round`; pilot: the rays are a pilot's,
            which only add their visibility to the groups' maps (the sums given are scratch).

    Returns:
        The slots still active, or -1 when a rating is negative or not finite.
    """
    G = points.shape[0]
    levels = heights.shape[0]
    settle_after, savings_after, min_savings = rule_f[4], rule_f[5], rule_f[6]
    fine_levels, pixels_per_slot = map_layout(heights, nested)
    # The moments' shift: the value of each point's very first candidate.
    for g in range(G):
        p = points[g]
        if counted[g] > 0 and count[p] == 0:
            r = first_ray[g]
            for ch in range(3):
                shift[p, ch] = 0.0
            if r >= 0:
                w = ray_w[r]
                if emissive:
                    if hit[r] >= 0:
                        for ch in range(3):
                            shift[p, ch] = np.float64(face_radiance[hit[r], ch]) * w
                    else:
                        for ch in range(3):
                            shift[p, ch] = np.float64(ray_Le[r, ch]) * w
                elif hit[r] != 0:
                    for ch in range(3):
                        shift[p, ch] = np.float64(ray_Le[r, ch]) * w
    traced_here = traced_buffer
    for g in range(G):
        traced_here[g] = 0
        deferred[g] = False
    if gcells is not None and rule_kind == EFFICIENT and not pilot and settle_after >= 0:
        # A group whose every adapting point is at its settle check keeps the round's rays out
        # of its map until the checks: if all its points settle, nothing reads the map again.
        for g0 in range(0, G, share):
            g1 = min(G, g0 + share)
            waits = False
            for g in range(g0, g1):
                if counted[g] > 0 and stats[g, SETTLED] == 0:
                    if not at_settle_check(stats, g, counted, settle_after):
                        waits = False
                        break
                    waits = True
            for g in range(g0, g1):
                deferred[g] = waits
    for r in range(n_rays):
        g = ray_slot[r]
        p = points[g]
        traced_here[g] += 1
        L0, L1, L2, value_w = returned(r, hit, emissive, face_radiance, ray_Le, ray_w)
        d0 = np.float64(L0) * value_w - shift[p, 0]
        d1 = np.float64(L1) * value_w - shift[p, 1]
        d2 = np.float64(L2) * value_w - shift[p, 2]
        sum1[p, 0] += d0
        sum1[p, 1] += d1
        sum1[p, 2] += d2
        sum2[p, 0] += d0 * d0
        sum2[p, 1] += d1 * d1
        sum2[p, 2] += d2 * d2
        if rule_kind == NO_RULE or (rule_kind == EFFICIENT and not pilot and stats[g, SETTLED] > 0):
            continue  # a settled point's rays teach nothing
        # Returned radiance (0 behind a black occluder) and the prediction.
        if value_w > 0:
            got = luminance(np.float64(L0), np.float64(L1), np.float64(L2))
        else:
            got = 0.0
        want = luminance(np.float64(ray_Le[r, 0]), np.float64(ray_Le[r, 1]), np.float64(ray_Le[r, 2]))
        a = ray_a[r]
        inv_a = 1.0 / a
        er, ec = ray_er[r], ray_ec[r]
        theta, phi = 0.0, 0.0
        if fine_levels:
            theta, phi = map_angles(ray_wi[r, 0], ray_wi[r, 1], ray_wi[r, 2], R)
        if rule_kind == PAPER:
            rating = ratio(got, want)
            if not (rating >= 0.0) or rating == math.inf:
                return -1
            for level in range(levels):
                q = map_record(g, level, er, ec, theta, phi, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested)
                if cells[q, 0] != current[g]:
                    cells[q, 1] = 0.0
                    cells[q, 2] = 0.0
                    cells[q, 0] = current[g]
                cells[q, 1] += rating * inv_a
                cells[q, 2] += inv_a
        else:
            q = map_record(g, 0, er, ec, theta, phi, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested)
            v = visibility(got, want)
            if gcells is not None and not deferred[g]:  # the ray's visibility, into its group's map
                ray_to_group(gcells, gtot, gcurrent, g, q, share, v, inv_a, got, want, pixels_per_slot, heights[0])
            if pilot:  # a pilot ray teaches the group only
                continue
            stats[g, VISIBLE] += (v if want > 0 else 1.0) * inv_a  # nothing predicted: nothing occluded
            if got < want:
                stats[g, DIMMED] += 1.0
            bw = ray_bw[r]
            u = got * bw
            u_pred = want * bw
            if not at_settle_check(stats, g, counted, settle_after):
                add_to_cells(cells, q, current[g], u, u_pred, inv_a, gcells is not None and got <= 0 and want > 0)
            # (else the point may settle at this round's check: its map is filled after it, if needed)
            uu = u * u
            stats[g, 1] += u / a
            stats[g, 2] += uu / a
            stats[g, 3] += u_pred * u_pred / a
            stats[g, 4] += inv_a
    # Candidates counted but not traced (value 0, d = -shift) are added to the sums once, after
    # the loop (engine.run: count - traced of them), so that the sums do not depend on how the
    # candidates fell into rounds (a group whose points all settle draws larger rounds).
    checking = 0
    for g in range(G):
        p = points[g]
        c = counted[g]
        check[g] = 0
        if c == 0:
            continue
        count[p] += c
        done[p] += c
        n_traced[p] += traced_here[g]
        if rule_kind == EFFICIENT:
            stats[g, 0] += c
            if settle_after >= 0 and stats[g, SETTLED] == 0 and stats[g, 0] >= settle_after:
                inv_a = stats[g, 4]
                if inv_a > 0 and inv_a - stats[g, VISIBLE] < (rule_f[3] - 1.0) * inv_a:
                    stats[g, SETTLED] = 1.0  # too little of its base is occluded for roulette to pay
                if savings_after >= 0 and stats[g, 0] >= savings_after and stats[g, SAVED] < min_savings * stats[g, 0]:
                    stats[g, SETTLED] = 1.0  # its roulette rejects too few candidates to pay for its map
                if stats[g, 0] - c < settle_after:
                    check[g] = 1
                    checking += 1
    if checking > 0:
        # The settle check, once, at the round in which a point reaches ``settle_after``
        # candidates: it settles if no ray was dimmed, or if every ray of the round fell in a cell
        # holding all of the point's predicted second moment (its acceptance is 1 whatever the
        # cell returns: a one-pixel sun); ``EfficiencyRule.count``. First the round's rays go
        # into the maps of the points that may go on adapting (in the same order: the same sums).
        for r in range(n_rays):
            g = ray_slot[r]
            if check[g] != 1 or stats[g, SETTLED] > 0 or stats[g, DIMMED] == 0:
                continue
            got, want, q = ray_feedback(
                r, g, hit, emissive, face_radiance, ray_Le, ray_w, ray_wi, ray_er, ray_ec, R, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested,
            )
            bw = ray_bw[r]
            add_to_cells(cells, q, current[g], got * bw, want * bw, 1.0 / ray_a[r], gcells is not None and got <= 0 and want > 0)
        for r in range(n_rays):
            g = ray_slot[r]
            if check[g] != 1 or stats[g, SETTLED] > 0 or stats[g, DIMMED] == 0:
                continue
            q = ray_record(r, g, ray_wi, ray_er, ray_ec, R, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested)
            if not cells[q, 3] >= ALL_OF * stats[g, 3]:
                check[g] = 2  # light elsewhere: keep adapting
        for g in range(G):
            if check[g] == 1:
                stats[g, SETTLED] = 1.0
        if gcells is not None:
            # The deferred groups with a point still adapting: their rays in the same order.
            for g0 in range(0, G, share):
                g1 = min(G, g0 + share)
                live = False
                for g in range(g0, g1):
                    live = live or (deferred[g] and stats[g, SETTLED] == 0)
                for g in range(g0, g1):
                    deferred[g] = live
            for r in range(n_rays):
                g = ray_slot[r]
                if not deferred[g]:
                    continue
                got, want, q = ray_feedback(
                    r, g, hit, emissive, face_radiance, ray_Le, ray_w, ray_wi, ray_er, ray_ec, R, fine_levels, pixels_per_slot, heights, offsets, row_terms, col_cells, nested,
                )
                ray_to_group(gcells, gtot, gcurrent, g, q, share, visibility(got, want), 1.0 / ray_a[r], got, want, pixels_per_slot, heights[0])
    still = 0
    for g in range(G):
        p = points[g]
        if active[g]:
            if budget == CANDIDATES:
                active[g] = done[p] < goal[p]
            else:
                active[g] = n_traced[p] < goal[p] and done[p] < limit[p]
            still += active[g]
    return still


PACKET = 8
"""Rays per Embree query (``rtcOccluded8``, ``rtcIntersect8``): consecutive rays of a round,
mostly one point's (one origin), cost 12-22% less a ray than single-ray queries (occlusion in
the window room, sphere shadow, clutter: 82.6 -> 64.0, 87.1 -> 77.0, 100.8 -> 85.9 ns), with
the same answers; 16 cost more."""

RAY_WORDS = 192
"""32-bit words of the ray scratch buffer: a 32-byte aligned ``RTCRayHit8`` (the ray's 12 x 8
words, the hit's 9 x 8 with one instance level and its instance primitives) and the packet's
valid mask (8 words) fit."""

NO_HIT = 0xFFFFFFFF  # RTC_INVALID_GEOMETRY_ID
FAR = 1e37  # the far end of every ray, as embreex sets it


@_inline
def trace_rays(n, ray_o, ray_d, hit, emissive, scene, occluded8, intersect8, rayhit, distance):
    """Trace the round's ``n`` rays with Embree into ``hit`` (int32), :data:`PACKET` consecutive
    rays a query: OCCLUDED (``rtcOccluded8``) 0 hit and -1 free, INTERSECT (``rtcIntersect8``,
    with ``emissive``) the primitive id or -1 (embreex's convention), and -1 for every ray
    without a scene (``scene`` 0). ``rayhit``: (:data:`RAY_WORDS`,) uint32 scratch.
    ``distance``: None, or (n,) float32 for INTERSECT's hit distances (:data:`FAR` on a miss)."""
    if scene == 0:
        for r in range(n):
            hit[r] = -1
        return
    # RTCRayHit8: the ray's 12 arrays of 8 (origin x, y, z, tnear, direction x, y, z, time,
    # tfar, mask, id, flags), then the hit's (normal x, y, z, u, v, primID, geomID, instID,
    # instPrimID: INTERSECT only); then the valid mask (-1 valid, 0 not).
    W = PACKET
    base = rayhit.ctypes.data
    address = (base + 31) // 32 * 32
    w = (address - base) // 4
    words = rayhit[w:w + 22 * W]
    f = words.view(np.float32)
    valid = words.view(np.int32)
    mask_at = 21 * W if emissive else 12 * W
    for start in range(0, n, W):
        m = min(W, n - start)
        for k in range(W):
            if k < m:
                r = start + k
                f[k], f[W + k], f[2 * W + k], f[3 * W + k] = ray_o[r, 0], ray_o[r, 1], ray_o[r, 2], 0.0
                f[4 * W + k], f[5 * W + k], f[6 * W + k], f[7 * W + k] = ray_d[r, 0], ray_d[r, 1], ray_d[r, 2], 0.0
                f[8 * W + k] = FAR
                words[9 * W + k], words[10 * W + k], words[11 * W + k] = MASK32, 0, 0
                if emissive:
                    words[17 * W + k], words[18 * W + k], words[19 * W + k] = NO_HIT, NO_HIT, NO_HIT  # primID, geomID, instID
                valid[mask_at + k] = -1
            else:
                valid[mask_at + k] = 0
        if emissive:
            intersect8(address + 4 * mask_at, scene, address, 0)
            for k in range(m):
                prim = words[17 * W + k]
                hit[start + k] = -1 if words[18 * W + k] == NO_HIT else np.int32(prim)
                if distance is not None:
                    distance[start + k] = f[8 * W + k]
        else:
            occluded8(address + 4 * mask_at, scene, address, 0)
            for k in range(m):
                hit[start + k] = 0 if f[8 * W + k] < 0.0 else -1  # Embree sets tfar to -inf on a hit


@_inline
def now(clock, timespec):
    """Seconds of the monotonic clock (``clock_gettime``; timespec: (2,) int64 scratch)."""
    clock(1, timespec.ctypes.data)
    return timespec[0] + 1e-9 * timespec[1]


@_jit
def run_groups(
    begin, end, group, fresh, most, K, settled_K, all_points, active, budget, goal, limit, done, normals, origins, ids, free,
    seq_kind, keys, halton_table, samp_kind, fraction,
    marginal, m_guide, conditional, c_guide, cos_edges, pixel_pdf, shape, R, rgb, col_cos, col_sin,
    point_bin, ps, cr_cdf, cr_guide, cc_cdf, cc_guide, fr_cdf, fr_guide, fc_cdf, fc_guide, row_start, col_start, bin_total, pixel_cell, pixel_ratio,
    rule_kind, current, cells, stats, rule_f, heights, offsets, a_min, row_terms, col_cells, nested,
    share, share_w, gcells, gtot, gcurrent,
    ray_slot, ray_o, ray_d, ray_wi, ray_er, ray_ec, ray_w, ray_bw, ray_a, ray_Le, counted, first_ray, skip_dark, bf, bi,
    count, shift, sum1, sum2, n_traced, traced_buffer, check, deferred,
    pilot_K, pilot_keys, pilot_goal, pilot_done, p_count, p_shift, p_sum1, p_sum2, p_traced, pilot_stats, pilot_active,
    emissive, face_radiance, scene, occluded8, intersect8, hit, rayhit, timed, clock, timespec, seconds,
):
    """The groups of ``group`` consecutive points from point ``begin`` to ``end``, one after the
    other, each through all of its rounds with no return to Python: draw (:func:`draw_round`),
    trace (:func:`trace_rays`), fold in (:func:`update_round`). Returns after about ``most``
    candidates; a later call goes on where this one stopped (the state is in the arrays).

    Args:
        begin, end: the points of this call (``all_points[begin:end]``); group: points a group;
        free: (P,) bool points settled from the start (nothing can occlude their rays:
            ``EfficiencyRule.settle_unoccludable``; all False but for the efficient rule that
            settles, without sharing);
        fresh: whether the group at ``begin`` starts here (False: it is part-way, from an
            earlier call); most: candidates after which the call returns.
        K: candidates per slot a round; settled_K: candidates per slot a round once every
            active slot of the efficient rule has settled (checked before every round; the rule
            is then :data:`NO_RULE`: a = 1, the same rays and estimates, the base's passes).
        active, current, stats, counted, first_ray, traced_buffer, check, deferred: (group,) per-slot
            arrays of the workspace; the rest up to ``check``: as in :func:`draw_round` and
            :func:`update_round`.
        pilot_K .. pilot_active: a pilot (``share="pilot"``; ``pilot_K`` 0: none): candidates per
            point, their keys, goal and counters (P,), their scratch sums, per-slot stats (all
            settled: a = 1) and active flags; the pilot is one round before a group's first,
            whose rays only fill the group's shared map.
        emissive, face_radiance, scene, occluded8, intersect8, rayhit: the trace, as in
            :func:`trace_rays` and :func:`update_round`; hit: (rays,) int32 scratch.
        timed: add the seconds of the three passes to ``seconds`` ((3,) float64), read with
            ``clock`` (``clock_gettime``) into ``timespec`` ((2,) int64 scratch).

    Returns:
        ``2 next + part_way``: the group to go on with (at point ``next``; ``end`` when all are
        done) and whether it is part-way; -1 when an acceptance probability is not in (0, 1],
        -2 when a rating is negative or not finite.
    """
    pilot_budget = budget - budget + CANDIDATES  # a variable: the kernels are compiled once for both kinds of round
    pilot_next = False
    g0 = begin
    work = 0
    while g0 < end:
        g1 = min(g0 + group, end)
        points = all_points[g0:g1]
        G = g1 - g0
        first = fresh  # the group's first round (points settled from the start draw it in the rule's round size)
        if fresh:  # empty maps (an epoch bump per slot) and statistics
            for g in range(G):
                current[g] += 1.0
                active[g] = True
                for c in range(STATS):
                    stats[g, c] = 0.0
                if free[points[g]]:  # nothing can occlude its rays: settled from the start
                    stats[g, SETTLED] = 1.0
            if gcells is not None:
                for s in range(gcurrent.shape[0]):
                    gcurrent[s] += 1.0
                    gtot[s, 0] = 0.0
                    gtot[s, 1] = 0.0
            if pilot_K > 0:  # settled slots (a = 1) drawing from the pilot's stream into scratch sums
                for g in range(G):
                    pilot_active[g] = not free[points[g]]  # (a point settled from the start teaches no one: no pilot)
                    for c in range(STATS):
                        pilot_stats[g, c] = 0.0
                    pilot_stats[g, SETTLED] = 1.0
                pilot_next = True
            fresh = False
        pilot = pilot_next
        pilot_next = False
        # The round's arrays: the pilot's or the gather's (the same types).
        k = pilot_K if pilot else K
        act = pilot_active if pilot else active
        st = pilot_stats if pilot else stats
        bud = pilot_budget if pilot else budget
        gl = pilot_goal if pilot else goal
        lim = pilot_goal if pilot else limit
        dn = pilot_done if pilot else done
        ky = pilot_keys if pilot else keys
        c_, sh_, s1_, s2_, nt_ = (p_count, p_shift, p_sum1, p_sum2, p_traced) if pilot else (count, shift, sum1, sum2, n_traced)
        kind = rule_kind
        if kind == EFFICIENT and rule_f[4] >= 0 and not pilot:
            settled = True
            for g in range(G):
                if act[g] and st[g, SETTLED] == 0:
                    settled = False
                    break
            if settled:  # a = 1 from now on: the base's rounds and passes (the same rays and estimates)
                kind = NO_RULE
                if not first:  # (a first round keeps its size: the sums are added in the same rounds)
                    k = settled_K
        clocked = timed and not pilot
        t0 = now(clock, timespec) if clocked else 0.0
        n = draw_round(
            points, act, k, bud, gl, lim, dn, nt_, normals, origins, ids,
            seq_kind, ky, halton_table, samp_kind, fraction,
            marginal, m_guide, conditional, c_guide, cos_edges, pixel_pdf, shape, R, rgb, col_cos, col_sin,
            point_bin, ps, cr_cdf, cr_guide, cc_cdf, cc_guide, fr_cdf, fr_guide, fc_cdf, fc_guide, row_start, col_start, bin_total, pixel_cell, pixel_ratio,
            kind, current, cells, st, rule_f, heights, offsets, a_min, row_terms, col_cells, nested,
            share, share_w, gcells, gtot, gcurrent,
            ray_slot, ray_o, ray_d, ray_wi, ray_er, ray_ec, ray_w, ray_bw, ray_a, ray_Le, counted, first_ray, skip_dark, bf, bi,
        )
        if n < 0:
            return -1
        t1 = now(clock, timespec) if clocked else 0.0
        trace_rays(n, ray_o, ray_d, hit, emissive, scene, occluded8, intersect8, rayhit, None)
        t2 = now(clock, timespec) if clocked else 0.0
        still = update_round(
            points, act, bud, gl, lim, n, hit, emissive, face_radiance,
            ray_slot, ray_wi, ray_er, ray_ec, ray_w, ray_bw, ray_a, ray_Le, counted, first_ray,
            c_, sh_, s1_, s2_, nt_, dn,
            kind, current, cells, st, rule_f, heights, offsets, row_terms, col_cells, nested, R, traced_buffer, check, deferred,
            share, gcells, gtot, gcurrent, pilot,
        )
        if still < 0:
            return -2
        if clocked:
            t3 = now(clock, timespec)
            seconds[0] += t1 - t0
            seconds[1] += t2 - t1
            seconds[2] += t3 - t2
        if pilot:
            continue
        for g in range(G):
            work += counted[g]
        if still == 0:
            g0 = g1
            fresh = True
        if work >= most:
            break
    return 2 * g0 + (0 if fresh else 1)
