"""Product sampling of ``L(w) max(0, n . w)``: environment radiance times the receiver's cosine.

Tables, built once per map and resolution (:func:`product_tables`, cached per map):

- **Normal bins.** Map-frame normals are binned on an octahedral grid of N x N cells
  (:func:`octahedral_bin`). Bin b has a centre ``c_b`` (its decoded middle) and an angular radius
  ``alpha_b``: every normal of the bin lies within ``alpha_b`` of ``c_b``.
- **Coarse cells.** The map's pixels are grouped into a lat-long grid of ``Hc x Wc`` blocks
  (row i of the map is in block row ``i Hc // H``, column j in ``j Wc // W``), each a patch
  ``[t0, t1] x [p0, p1]`` of the sphere with a mass ``E_c = sum lum_p Omega_p`` over its pixels
  (luminance times exact solid angle, as for the environment sampler).
- **Lobes.** ``lobe_bc = cos(max(0, g_bc - alpha_b))`` where ``g_bc - alpha_b < pi / 2``, else 0, with
  ``g_bc`` the smallest angle between ``c_b`` and a direction of cell c
  (:func:`max_cosine_over_cells`, exact). By the triangle inequality on the sphere,
  ``angle(n, w) >= g_bc - alpha_b`` for every normal n of the bin and direction w of the cell, so
  the lobe is an upper bound of ``n . w`` over both.

A direction for a normal of bin b is drawn hierarchically: a coarse cell c with probability
``P_b(c) = E_c lobe_bc / Z_b`` (``Z_b = sum_c E_c lobe_bc``; a marginal over coarse rows, then the
row's conditional), then a pixel p of c with probability ``lum_p Omega_p / E_c`` (the same two
steps inside the cell), then a point uniform in solid angle inside the pixel (linear in
cos(theta) and phi, as :class:`~torch_affinity.samplers.EnvironmentSampler`). Each step inverts a
CDF with the previous remainder, monotone per coordinate, so low-discrepancy points keep their
structure. The solid-angle pdf is exact and cheap for any direction and normal:

    ``pdf(w | n) = P_b(c) lum_p / E_c``,   b the bin of n, p the pixel of w, c the cell of p.

**Support (unbiasedness).** Wherever the integrand is positive, ``lum_p > 0`` and ``n . w > 0``.
Then ``E_c >= lum_p Omega_p > 0``, and ``lobe_bc >= n . w > 0`` because the lobe bounds the cosine of
every normal of the bin, the point's own normal included, so ``P_b(c) > 0`` and the pdf is
positive: the estimator ``f / pdf`` is unbiased for any normal, at bin boundaries and at grazing
angles alike. (A bin whose total ``Z_b`` is 0 has an integrand of 0 for all of its normals, and
its pdf is 0: weight 0.)

**Bounded weights.** The weight of a sample is ``cos / pdf = (n . w) Z_b / (lobe_bc lum_p)``, so
the unoccluded estimate ``L w`` (luminance) is at most ``Z_b``. For a point with unoccluded irradiance
``E`` (luminance) the relative variance of one sample is therefore at most ``Z_b / E - 1``
(``Var = E[x^2] - E^2 <= Z_b E - E^2``): under a constant map every estimate lies in ``[0, Z_b]``
and :meth:`ProductSampler.variance_bound` gives that bound; it falls as the grids are refined.

**Radii.** ``alpha_b`` is the largest angle between ``c_b`` and a set of points of the bin: its
corners, the points where its edges cross a line on which the octahedral map changes face (the
axes, the diagonals ``|u| + |v| = 1``) and the points where those lines meet inside it
(:func:`_bin_vertices`). The map is affine on each face piece of the bin, so every piece is a
convex polygon on an octahedron face with vertices among those points, and its central
projection a convex spherical polygon with the decoded points as vertices. Within 90 degrees of
``c_b`` (checked), ``c_b . x`` has no interior minimum along a great circle, so a piece's farthest
point from ``c_b`` is a vertex. Radii and angles get a margin of ``RADIUS_MARGIN`` against rounding.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import torch

from ..envmap import EnvironmentMap, check_environment_map
from ..warp import TWO_PI
from .distribution import cdf_rows, fit_guide, invert_cdf
from .environment import INSIDE, _directions, pixel_mass, row_cos_edges
from .record import DirectionSample

RADIUS_MARGIN = 1e-9
"""Radians added to every bin radius and taken off every bin-to-cell angle: covers their rounding."""

DEFAULT_BINS = 17
"""Octahedral normal bins per side (N x N bins)."""

DEFAULT_CELLS = 64
"""Coarse rows of the map (columns are twice as many), at most the map's own size."""


def octahedral_encode(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Octahedral coordinates (u, v) in [-1, 1]^2 of unit vectors ``m`` (N, 3) float64.

    The upper hemisphere (z >= 0) maps to the diamond ``|u| + |v| <= 1``, the lower one is folded
    into the four corners.
    """
    s = m.abs().sum(1).clamp_min(1e-300)
    x, y, z = m[:, 0] / s, m[:, 1] / s, m[:, 2] / s
    sx = torch.where(x >= 0, 1.0, -1.0).to(m.dtype)
    sy = torch.where(y >= 0, 1.0, -1.0).to(m.dtype)
    lower = z < 0
    u = torch.where(lower, (1.0 - y.abs()) * sx, x)
    v = torch.where(lower, (1.0 - x.abs()) * sy, y)
    return u, v


def octahedral_decode(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Unit vectors (N, 3) float64 of octahedral coordinates ``u``, ``v`` (N,) in [-1, 1]."""
    z = 1.0 - u.abs() - v.abs()
    su = torch.where(u >= 0, 1.0, -1.0).to(u.dtype)
    sv = torch.where(v >= 0, 1.0, -1.0).to(v.dtype)
    lower = z < 0
    x = torch.where(lower, (1.0 - v.abs()) * su, u)
    y = torch.where(lower, (1.0 - u.abs()) * sv, v)
    p = torch.stack((x, y, z), 1)
    return p / p.norm(dim=1, keepdim=True)


def octahedral_bin(m: torch.Tensor, bins: int) -> torch.Tensor:
    """Bin ``row * bins + col`` (N,) int64 of map-frame unit normals ``m`` (N, 3) on a bins x bins grid."""
    u, v = octahedral_encode(m)
    col = ((u + 1.0) * (0.5 * bins)).to(torch.int64).clamp_(0, bins - 1)
    row = ((v + 1.0) * (0.5 * bins)).to(torch.int64).clamp_(0, bins - 1)
    return row * bins + col


FOLDS = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1.0, 1.0, 1.0), (1.0, 1.0, -1.0), (1.0, -1.0, 1.0), (1.0, -1.0, -1.0))
"""The lines ``a u + b v = c`` across which the octahedral map changes face (the axes and the
diagonals ``|u| + |v| = 1``, extended)."""

MEETS = ((0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
"""The points where those lines meet inside the square."""


def _bin_vertices(u0: torch.Tensor, u1: torch.Tensor, v0: torch.Tensor, v1: torch.Tensor) -> torch.Tensor:
    """Octahedral points (B, K, 2) float64 of bins ``[u0, u1] x [v0, v1]`` (each (B,)): the corners,
    where the edges cross a fold line, and the fold lines' meeting points inside, repeating a
    corner where a point does not exist. Every face piece of a bin is a convex polygon with
    vertices among them."""
    B = u0.shape[0]
    points = [torch.stack((u, v), 1) for u in (u0, u1) for v in (v0, v1)]
    corner = points[0]
    for a, b, c in FOLDS:
        for u_fixed in (u0, u1):  # vertical edges: a u + b v = c at u = u_fixed
            if b != 0.0:
                v = (c - a * u_fixed) / b
                ok = (v >= v0) & (v <= v1)
                points.append(torch.where(ok[:, None], torch.stack((u_fixed, v), 1), corner))
        for v_fixed in (v0, v1):  # horizontal edges
            if a != 0.0:
                u = (c - b * v_fixed) / a
                ok = (u >= u0) & (u <= u1)
                points.append(torch.where(ok[:, None], torch.stack((u, v_fixed), 1), corner))
    for mu, mv in MEETS:
        ok = (u0 <= mu) & (mu <= u1) & (v0 <= mv) & (mv <= v1)
        points.append(torch.where(ok[:, None], torch.tensor([mu, mv], dtype=torch.float64).expand(B, 2), corner))
    return torch.stack(points, 1)


def _bin_cones(bins: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres (B, 3) and angular radii (B,) float64 of the octahedral bins (module docstring)."""
    edges = torch.linspace(-1.0, 1.0, bins + 1, dtype=torch.float64)
    row, col = torch.meshgrid(torch.arange(bins), torch.arange(bins), indexing="ij")
    row, col = row.reshape(-1), col.reshape(-1)
    u0, u1, v0, v1 = edges[col], edges[col + 1], edges[row], edges[row + 1]
    centre = octahedral_decode(0.5 * (u0 + u1), 0.5 * (v0 + v1))  # (B, 3)
    uv = _bin_vertices(u0, u1, v0, v1)  # (B, K, 2)
    vertices = octahedral_decode(uv[..., 0].reshape(-1), uv[..., 1].reshape(-1)).reshape(*uv.shape[:2], 3)
    cos = (vertices * centre[:, None, :]).sum(2).clamp(-1.0, 1.0)
    radius = torch.acos(cos).amax(1) + RADIUS_MARGIN
    if bool((radius >= 0.5 * math.pi).any()):  # the vertex argument needs every bin within 90 degrees of its centre
        raise ValueError(f"normal bins too coarse: {bins} x {bins}")
    return centre, radius


def _block_edges(n: int, blocks: int) -> torch.Tensor:
    """First index (blocks + 1,) int64 of each block when index i is in block ``i blocks // n``."""
    return (torch.arange(blocks + 1, dtype=torch.int64) * n + blocks - 1) // blocks


def _cell_bounds(H: int, W: int, Hc: int, Wc: int) -> tuple[torch.Tensor, ...]:
    """theta and phi ranges (Hc,), (Hc,), (Wc,), (Wc,) float64 of the coarse cells' map-frame patches."""
    rows, cols = _block_edges(H, Hc).to(torch.float64), _block_edges(W, Wc).to(torch.float64)
    return rows[:-1] * (math.pi / H), rows[1:] * (math.pi / H), cols[:-1] * (TWO_PI / W), cols[1:] * (TWO_PI / W)


def max_cosine_over_cells(c: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor, p0: torch.Tensor, p1: torch.Tensor) -> torch.Tensor:
    """``max c . w`` (B, Hc, Wc) float64 over directions w of every lat-long patch
    ``[t0, t1] x [p0, p1]`` (theta (Hc,), phi (Wc,)) for unit vectors ``c`` (B, 3) float64.

    Exact: for any theta the best phi is the one of the patch nearest (around the circle) to the
    azimuth of c, whatever theta is; then ``c . w = A sin(theta) + B cos(theta)`` with
    ``A = |c_xy| cos(dphi)``, ``B = c_z`` is a sinusoid in theta, largest at an end of ``[t0, t1]`` or
    at its crest.
    """
    azimuth = torch.atan2(c[:, 1], c[:, 0]) % TWO_PI  # (B,)
    inside = ((azimuth[:, None] - p0[None, :]) % TWO_PI) <= (p1 - p0)[None, :]  # (B, Wc)
    to_p0 = torch.remainder(azimuth[:, None] - p0[None, :], TWO_PI)
    to_p1 = torch.remainder(p1[None, :] - azimuth[:, None], TWO_PI)
    dphi = torch.where(inside, 0.0, torch.minimum(torch.minimum(to_p0, TWO_PI - to_p0), torch.minimum(to_p1, TWO_PI - to_p1)))
    A = c[:, :2].norm(dim=1)[:, None] * torch.cos(dphi)  # (B, Wc)
    Bz = c[:, 2][:, None, None]
    A = A[:, None, :]  # (B, 1, Wc)
    crest = torch.atan2(A, Bz)  # theta of the sinusoid's maximum, in (-pi, pi]
    s0, c0, s1, c1 = (f(t)[None, :, None] for t in (t0, t1) for f in (torch.sin, torch.cos))
    ends = torch.maximum(A * s0 + Bz * c0, A * s1 + Bz * c1)
    at_crest = (crest >= t0[None, :, None]) & (crest <= t1[None, :, None])
    return torch.where(at_crest, torch.sqrt(A * A + Bz * Bz), ends).clamp(-1.0, 1.0)


def cosine_bound(centre_angle: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """``cos(max(0, angle - radius))`` where ``angle - radius < pi / 2``, else 0 (float64, broadcast)."""
    gap = (centre_angle - radius).clamp_min(0.0)
    return torch.where(gap < 0.5 * math.pi, torch.cos(gap), 0.0).clamp_min(0.0)


@dataclass(frozen=True)
class Table:
    """CDFs of ``rows`` piecewise-constant distributions of ``bins`` bins each, end to end, with
    their guide tables (:func:`~torch_affinity.samplers.distribution.invert_cdf`)."""

    cdf: torch.Tensor  # (rows * (bins + 1),) float64
    guide: torch.Tensor  # (rows * (buckets + 1),) int32
    bins: int
    buckets: int
    steps: int

    @classmethod
    def of(cls, mass: torch.Tensor) -> Table:
        """The tables of the non-negative masses (..., bins) float64 (rows of zero mass uniform);
        guides of at most twice as many cells as bins (a few binary-search steps at worst)."""
        mass = mass.reshape(-1, mass.shape[-1])
        cdf = cdf_rows(mass)
        guide, buckets, steps = fit_guide(cdf, max_buckets=1 << mass.shape[1].bit_length())
        return cls(cdf.reshape(-1).contiguous(), guide.reshape(-1).contiguous(), mass.shape[1], buckets, steps)

    def invert(self, u: torch.Tensor, row: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Bin (N,) int64 of ``u`` (N,) float64 under distribution ``row`` (N,) int64, the offset
        ``(u - cdf[bin]) / width`` (N,) float64 in [0, 1] inside it, and the width (N,) float64."""
        i = invert_cdf(self.cdf, self.guide, u, row, self.bins, self.buckets, self.steps).to(torch.int64)
        k = row * (self.bins + 1) + i
        c0, c1 = self.cdf[k], self.cdf[k + 1]
        return i, ((u - c0) / (c1 - c0).clamp_min(1e-300)).clamp(0.0, 1.0), c1 - c0

    def width(self, row: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        """Probability (N,) float64 of bin ``i`` (N,) of distribution ``row`` (N,)."""
        k = row * (self.bins + 1) + i
        return self.cdf[k + 1] - self.cdf[k]


@dataclass(frozen=True)
class ProductTables:
    """The product sampler's tables for one map: B = N x N normal bins, Hc x Wc coarse cells of at
    most bh x bw pixels.

    Attributes:
        bins: N; row_start: (Hc + 1,) int64 first map row of every coarse row (then H);
            col_start: (Wc + 1,) int64 first map column of every coarse column (then W).
        coarse_rows: per bin, the distribution of ``E_c lobe_bc`` over coarse rows (B tables);
            coarse_cols: per bin and coarse row, over its cells (B * Hc tables).
        fine_rows: per cell, the distribution of ``lum_p Omega_p`` over its pixel rows (C tables of bh
            bins, padding of zero mass); fine_cols: per cell and pixel row, over its pixels
            (C * bh tables of bw bins).
        bin_total: (B,) float64 ``Z_b`` (0: the bin's integrand is 0, pdf 0).
        pixel_cell: (H * W,) int64 coarse cell ``row * Wc + col`` of every pixel.
        pixel_ratio: (H * W,) float64 ``lum_p / E_c`` (0 in cells of zero mass).
    """

    bins: int
    row_start: torch.Tensor
    col_start: torch.Tensor
    coarse_rows: Table
    coarse_cols: Table
    fine_rows: Table
    fine_cols: Table
    bin_total: torch.Tensor
    pixel_cell: torch.Tensor
    pixel_ratio: torch.Tensor

    @property
    def cell_rows(self) -> int:
        return len(self.row_start) - 1

    @property
    def cell_cols(self) -> int:
        return len(self.col_start) - 1

    @property
    def nbytes(self) -> int:
        """Bytes the tables hold."""
        tensors = [self.row_start, self.col_start, self.bin_total, self.pixel_cell, self.pixel_ratio]
        for t in (self.coarse_rows, self.coarse_cols, self.fine_rows, self.fine_cols):
            tensors += [t.cdf, t.guide]
        return sum(t.numel() * t.element_size() for t in tensors)


def _build_tables(env: EnvironmentMap, bins: int, cells: int) -> ProductTables:
    H, W = env.height, env.width
    Hc, Wc = min(cells, H), min(2 * cells, W)
    lum, mass = pixel_mass(env)  # (H, W)
    cell_of_row, cell_of_col = torch.arange(H) * Hc // H, torch.arange(W) * Wc // W
    pixel_cell = (cell_of_row[:, None] * Wc + cell_of_col[None, :]).reshape(-1)
    C = Hc * Wc
    cell_mass = torch.zeros(C, dtype=torch.float64).index_add_(0, pixel_cell, mass.reshape(-1))
    # Bins x cells: mass times the cosine bound.
    b_centre, b_radius = _bin_cones(bins)
    nearest = torch.acos(max_cosine_over_cells(b_centre, *_cell_bounds(H, W, Hc, Wc)).reshape(bins * bins, C))
    coarse = (cell_mass[None, :] * cosine_bound(nearest - RADIUS_MARGIN, b_radius[:, None])).reshape(bins * bins, Hc, Wc)
    # Cells x their pixels, padded to the largest block (padding has mass 0: zero width).
    row_start, col_start = _block_edges(H, Hc), _block_edges(W, Wc)
    bh, bw = int((row_start[1:] - row_start[:-1]).max()), int((col_start[1:] - col_start[:-1]).max())
    rows = row_start[:-1, None] + torch.arange(bh)[None, :]  # (Hc, bh)
    cols = col_start[:-1, None] + torch.arange(bw)[None, :]  # (Wc, bw)
    row_ok, col_ok = rows < row_start[1:, None], cols < col_start[1:, None]
    fine = mass[rows.clamp(max=H - 1)[:, None, :, None], cols.clamp(max=W - 1)[None, :, None, :]]  # (Hc, Wc, bh, bw)
    fine = fine * (row_ok[:, None, :, None] & col_ok[None, :, None, :])
    cm = cell_mass[pixel_cell]
    pixel_ratio = torch.where(cm > 0, lum.reshape(-1) / torch.where(cm > 0, cm, 1.0), 0.0)
    return ProductTables(
        bins, row_start, col_start, Table.of(coarse.sum(2)), Table.of(coarse), Table.of(fine.sum(3)), Table.of(fine),
        coarse.sum((1, 2)), pixel_cell.contiguous(), pixel_ratio.contiguous(),
    )


_cache: weakref.WeakKeyDictionary[EnvironmentMap, dict[tuple[int, int], ProductTables]] = weakref.WeakKeyDictionary()


def product_tables(env: EnvironmentMap, bins: int = DEFAULT_BINS, cells: int = DEFAULT_CELLS) -> ProductTables:
    """The tables of ``env`` for ``bins`` x ``bins`` normal bins and ``cells`` coarse rows, built
    once per map and sizes (cached while the map lives).

    Raises:
        ValueError: ``bins`` not in [4, 64], or ``cells`` not in [1, 256].
    """
    from ..validation import check_int

    bins = check_int("product normal bins", bins, 4, 64)
    cells = check_int("product coarse cells", cells, 1, 256)
    per_map = _cache.setdefault(env, {})
    if (bins, cells) not in per_map:
        per_map[(bins, cells)] = _build_tables(env, bins, cells)
    return per_map[(bins, cells)]


def _pdf_at(tables: ProductTables, b: torch.Tensor, pixel: torch.Tensor) -> torch.Tensor:
    """``P_b(c) lum_p / E_c`` (N,) float64 for bins ``b`` (N,) and pixels ``pixel`` (N,) int64."""
    Hc, Wc = tables.cell_rows, tables.cell_cols
    cell = tables.pixel_cell[pixel]
    r, q = cell // Wc, cell % Wc
    p = tables.coarse_rows.width(b, r) * tables.coarse_cols.width(b * Hc + r, q) * tables.pixel_ratio[pixel]
    return torch.where(tables.bin_total[b] > 0, p, 0.0)


class ProductSampler:
    """Samples directions proportionally to (a tight upper bound of) ``L(w) max(0, n . w)``.

    Unbiased for any normal, wherever the integrand vanishes outside the map's non-black pixels
    (black occluders); with emitting occluders combine it with a hemisphere sampler
    (:class:`~torch_affinity.samplers.MixtureSampler` with a
    :class:`~torch_affinity.samplers.CosineSampler`). The proof of the support, the bound of the
    weights and the table layout are in :mod:`torch_affinity.samplers.product`.

    Args:
        env: the environment map.
        bins: octahedral normal bins per side (4 to 64; default 17: 289 bins, odd so that the
            bin of the +Z normal, the most common one, is centred on it).
        cells: coarse rows of the map (columns twice as many, both at most the map's; default 64).

    Raises:
        ValueError: bad ``bins`` or ``cells``.
    """

    dims = 2
    rays_per_candidate = 1

    def __init__(self, env: EnvironmentMap, bins: int = DEFAULT_BINS, cells: int = DEFAULT_CELLS) -> None:
        self.env = check_environment_map(env, "ProductSampler")
        self.tables = product_tables(env, bins, cells)
        self.cos_edges = row_cos_edges(env.height)
        self.total = float(self.tables.bin_total.max())  # 0 only for a black map
        self.to_world = env.to_world.reshape(-1).contiguous()
        self._rgb_channels = env._flat_rgb.T.contiguous()

    def bin(self, n: torch.Tensor) -> torch.Tensor:
        """Normal bin (N,) int64 of world unit normals ``n`` (N, 3) float64."""
        return octahedral_bin(self.env.to_map(n.to(torch.float64)), self.tables.bins)

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """Sample one direction per row.

        Hierarchical and monotone per coordinate, like the environment sampler's two CDFs:
        ``u[:, 0]`` chooses the coarse row from the normal's bin, ``u[:, 1]`` the cell in it; their
        remainders choose the pixel row and the pixel of the cell, and the remainders of those
        place the direction in the pixel (cos(theta), then phi).

        Args:
            u: (N, 2) float64 points in [0, 1)^2.
            n: (N, 3) float64 unit normals.

        Returns:
            A :class:`DirectionSample` of N directions (``pixel``: the chosen map pixel).
        """
        t = self.tables
        u = u.to(torch.float64)
        n = n.to(torch.float64).contiguous()
        H, W = self.env.height, self.env.width
        Hc, Wc, bh = t.cell_rows, t.cell_cols, t.fine_rows.bins
        b = self.bin(n)
        r, f0, p_row = t.coarse_rows.invert(u[:, 0].contiguous(), b)
        q, f1, p_col = t.coarse_cols.invert(u[:, 1].contiguous(), b * Hc + r)
        cell = r * Wc + q
        i, f0, _ = t.fine_rows.invert(f0.clamp(max=INSIDE), cell)
        j, f1, _ = t.fine_cols.invert(f1.clamp(max=INSIDE), cell * bh + i)
        row = (t.row_start[r] + i).clamp(max=H - 1)
        col = (t.col_start[q] + j).clamp(max=W - 1)
        pixel = row * W + col
        f0 = f0.clamp(max=torch.where(row == H - 1, 1.0, INSIDE))  # the bottom row may reach the pole
        f1 = f1.clamp(max=INSIDE)
        e0 = self.cos_edges[row]
        cos_t = e0 + f0 * (self.cos_edges[row + 1] - e0)
        phi = (col + f1) * (TWO_PI / W)
        pdf = torch.where(t.bin_total[b] > 0, p_row * p_col * t.pixel_ratio[pixel], 0.0)
        wi, weight = _directions(cos_t, phi, pdf, n, self.to_world)
        return DirectionSample(wi, pdf, weight, self._rgb_channels.index_select(1, pixel).T, pixel)

    def pdf(self, wi: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """Solid-angle pdf (N,) float64 of world directions ``wi`` (N, 3) about normals ``n`` (N, 3)."""
        return _pdf_at(self.tables, self.bin(n), self.env.pixel_index(wi.to(torch.float64)))

    def variance_bound(self, n: torch.Tensor, irradiance: torch.Tensor) -> torch.Tensor:
        """Bound (N,) float64 of the relative variance of one unoccluded sample, ``Z_b / E - 1``,
        for normals ``n`` (N, 3) whose exact unoccluded irradiance luminance is ``irradiance`` (N,)
        (``pi L`` under a constant map of luminance L): the tables' resolution limit, 0 for exact
        product sampling (module docstring, "Bounded weights")."""
        return self.tables.bin_total[self.bin(n)] / irradiance.to(torch.float64) - 1.0
