"""Tests of gonio.reconstruction.geometry: Rusinkiewicz coordinates, cells, lookups."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gonio.reconstruction import geometry as g
from gonio.reconstruction.grid import GRID_SHAPE, N_CELLS, TABLE_SHAPE, cell_angles

HALF_PI = math.pi / 2
N_VALID = 1_111_432  # cells with both directions above the horizon (76.2 %)


def hemisphere(rng, n):
    """``n`` random unit directions above the horizon (uniform in solid angle)."""
    z = rng.uniform(1e-3, 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def wrap(angle):
    """Angle difference folded into [-pi, pi)."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def centre_angles(i, j, k):
    """Angles of the centre of cell (i, j, k): index + 0.5 in each continuous coordinate.

    The grid angles themselves sit exactly on the lower cell boundary, where
    ``floor`` of a value that should be ``i`` can come out ``i - 1`` after the
    round trip through directions (floating error), so tests that must land in
    a given cell use the centre.
    """
    i, j, k = (np.asarray(a, dtype=float) for a in (i, j, k))
    return ((i + 0.5) / 90) ** 2 * HALF_PI, (j + 0.5) / 90 * HALF_PI, (k + 0.5) / 180 * math.pi


def directions_of(theta_h, theta_d, phi_d, phi_h=0.7):
    return g.io_from_half_diff(theta_h, phi_h, theta_d, phi_d)


@pytest.fixture(scope="module")
def index_table():
    """A table whose value in cell (i, j, k) is (i, j, k): lookups return indices."""
    return np.stack(np.indices(GRID_SHAPE), axis=-1).astype(float)


@pytest.fixture(scope="module")
def random_table():
    """Random positive values on valid cells, -1 on the geometrically invalid ones."""
    rng = np.random.default_rng(7)
    table = rng.uniform(0.5, 1.5, TABLE_SHAPE)
    table[~g.geometric_valid_mask()] = -1.0
    table.setflags(write=False)
    return table


# -------------------------------------------------------- half/diff <-> io


def test_known_configurations():
    a = 0.4
    s, c = math.sin(a), math.cos(a)
    # mirror pair in the x-z plane: h is the normal, d is wi
    th, ph, td, pd = g.half_diff_from_io([s, 0, c], [-s, 0, c])
    assert (th, ph, td, pd) == pytest.approx((0, 0, a, 0), abs=1e-12)
    # wi = wo tilted towards +x: h = wi, no difference angle
    th, ph, td, _ = g.half_diff_from_io([s, 0, c], [s, 0, c])
    assert (th, ph, td) == pytest.approx((a, 0, 0), abs=1e-7)
    # wi = wo tilted towards +y: phi_h = pi/2
    th, ph, td, _ = g.half_diff_from_io([0, s, c], [0, s, c])
    assert (th, ph, td) == pytest.approx((a, HALF_PI, 0), abs=1e-7)
    # mirror pair in the y-z plane: d points along +y, phi_d = pi/2
    th, _, td, pd = g.half_diff_from_io([0, s, c], [0, -s, c])
    assert (th, td, pd) == pytest.approx((0, a, HALF_PI), abs=1e-12)


def test_io_half_diff_round_trip_on_random_directions():
    rng = np.random.default_rng(0)
    wi, wo = hemisphere(rng, 20_000), hemisphere(rng, 20_000)
    th, ph, td, pd = g.half_diff_from_io(wi, wo)
    assert np.all((th >= 0) & (th <= HALF_PI)) and np.all((td >= 0) & (td <= HALF_PI))
    assert np.all((pd > -math.pi - 1e-15) & (pd <= math.pi))
    wi2, wo2 = g.io_from_half_diff(th, ph, td, pd)
    np.testing.assert_allclose(wi2, wi, atol=1e-12)
    np.testing.assert_allclose(wo2, wo, atol=1e-12)
    # independent meaning of the angles
    h = (wi + wo) / np.linalg.norm(wi + wo, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.cos(th), h[:, 2], atol=1e-12)
    np.testing.assert_allclose(np.cos(td), np.sum(wi * h, axis=-1), atol=1e-12)
    np.testing.assert_allclose(np.arctan2(h[:, 1], h[:, 0]), ph, atol=1e-12)


def test_half_diff_of_one_pair_equals_the_array_form():
    rng = np.random.default_rng(5)
    wi = rng.normal(size=(2000, 3)) * [1, 1, 0.2] + [0, 0, 0.5]
    wo = rng.normal(size=(2000, 3)) * 3.0  # not normalised: both forms normalise
    expected = np.stack(g.half_diff_from_io(wi, wo), axis=-1)
    got = np.array([g.half_diff_of_pair(a, b) for a, b in zip(wi, wo)])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_half_diff_io_round_trip_on_random_angles():
    rng = np.random.default_rng(1)
    n = 20_000
    th = rng.uniform(0.01, HALF_PI - 0.01, n)
    td = rng.uniform(0.01, HALF_PI - 0.01, n)
    ph = rng.uniform(-math.pi, math.pi, n)
    pd = rng.uniform(-math.pi, math.pi, n)
    wi, wo = g.io_from_half_diff(th, ph, td, pd)
    np.testing.assert_allclose(np.linalg.norm(wi, axis=-1), 1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(wo, axis=-1), 1, atol=1e-12)
    th2, ph2, td2, pd2 = g.half_diff_from_io(wi, wo)
    np.testing.assert_allclose(th2, th, atol=1e-9)
    np.testing.assert_allclose(td2, td, atol=1e-9)
    np.testing.assert_allclose(wrap(ph2 - ph), 0, atol=1e-9)
    np.testing.assert_allclose(wrap(pd2 - pd), 0, atol=1e-9)


def test_reciprocity_turns_phi_d_by_pi():
    rng = np.random.default_rng(2)
    wi, wo = hemisphere(rng, 1000), hemisphere(rng, 1000)
    th, _, td, pd = g.half_diff_from_io(wi, wo)
    th2, _, td2, pd2 = g.half_diff_from_io(wo, wi)
    np.testing.assert_allclose(th2, th, atol=1e-12)
    np.testing.assert_allclose(td2, td, atol=1e-12)
    np.testing.assert_allclose(wrap(pd2 - pd - math.pi), 0, atol=1e-9)


def test_directions_need_not_be_normalised():
    rng = np.random.default_rng(3)
    wi, wo = hemisphere(rng, 100), hemisphere(rng, 100)
    a = g.half_diff_from_io(wi, wo)
    b = g.half_diff_from_io(3.0 * wi, 0.2 * wo)
    for x, y in zip(a, b):
        np.testing.assert_allclose(y, x, atol=1e-12)


# ----------------------------------------------------------------- cell_index


def test_cell_index_by_hand():
    # normal incidence and exit: the first cell
    assert g.cell_index(0.0, 0.0, 0.0) == (0, 0, 0)
    assert g.cell_of_directions([0, 0, 1], [0, 0, 1]) == 0
    # theta_h = 0.3: sqrt(0.3 / (pi/2)) * 90 = 39.33 -> 39 (a uniform grid would give 17)
    # theta_d = 0.5: 0.5 / (pi/2) * 90 = 28.65 -> 28
    # phi_d = 1.0: 1.0 / pi * 180 = 57.30 -> 57
    assert g.cell_index(0.3, 0.5, 1.0) == (39, 28, 57)
    # theta_h = 1.0: sqrt(1 / (pi/2)) * 90 = 71.81 -> 71
    assert g.cell_index(1.0, 0.0, 0.0)[0] == 71
    # negative phi_d folds by +pi: -1.0 + pi = 2.1416; / pi * 180 = 122.70 -> 122
    assert g.cell_index(0.0, 0.0, -1.0)[2] == 122
    assert g.cell_index(0.0, 0.0, -1e-9)[2] == 179


def test_cell_index_clamps():
    # exactly at the top end, and beyond, the last cell
    assert g.cell_index(HALF_PI, HALF_PI, math.pi) == (89, 89, 179)
    assert g.cell_index(2.0, 2.0, 3.5) == (89, 89, 179)
    # a negative theta_h (round-off) is the first cell
    assert g.cell_index(-1e-12, 0.0, 0.0) == (0, 0, 0)


def test_cell_index_is_vectorised():
    shape = (4, 5)
    i, j, k = g.cell_index(np.full(shape, 0.3), np.full(shape, 0.5), np.full(shape, -1.0))
    assert i.shape == j.shape == k.shape == (4, 5)
    assert np.all(i == 39) and np.all(j == 28) and np.all(k == 122)
    assert i.dtype.kind == "i"


def test_cell_of_directions_of_every_cell():
    # Directions of every valid cell (at its centre; see centre_angles) with
    # an arbitrary phi_h come back to that cell; swapped (reciprocity), they
    # give phi_d in (-pi, 0), which must fold back to the same cell.
    i, j, k = np.indices(GRID_SHAPE).reshape(3, -1)
    wi, wo = directions_of(*centre_angles(i, j, k), phi_h=0.7)
    valid = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    assert valid.sum() > 0.75 * N_CELLS
    flat = np.arange(N_CELLS)[valid]
    wi, wo = wi[valid], wo[valid]
    np.testing.assert_array_equal(g.cell_of_directions(wi, wo), flat)
    np.testing.assert_array_equal(g.cell_of_directions(wo, wi), flat)


# --------------------------------------------------------------- validity


def test_geometric_valid_mask_count():
    mask = g.geometric_valid_mask()
    assert mask.shape == GRID_SHAPE and mask.dtype == bool
    assert mask.sum() == N_VALID
    # normal view of a flat-ish configuration is valid; grazing theta_d with a
    # large theta_h in the plane of incidence puts wi below the horizon
    assert mask[0, 0, 0] and mask[0, 89, 0]
    assert not mask[89, 89, 0]


def test_geometric_valid_mask_equals_generated_file(merl_table):
    table = merl_table("dark-red-paint")
    np.testing.assert_array_equal(g.valid_mask(table), g.geometric_valid_mask())


def test_valid_mask_needs_all_three_channels():
    table = np.ones((2, 3))
    table[1, 2] = -1e-9
    np.testing.assert_array_equal(g.valid_mask(table), [True, False])


def test_incoming_cosine_at_theta_h_zero():
    # theta_h = 0: the difference vector is wi, so cos theta_i = cos theta_d
    j = np.arange(90)
    flat = np.ravel_multi_index((np.zeros_like(j), j, np.full_like(j, 17)), GRID_SHAPE)
    np.testing.assert_allclose(g.incoming_cosine(flat), np.cos(j / 90 * HALF_PI), atol=1e-12)


# --------------------------------------------------------------- lookups


def test_lookup_nearest_returns_the_cell_of_each_direction(index_table):
    rng = np.random.default_rng(4)
    cells = rng.integers(0, N_CELLS, 5000)
    i, j, k = np.unravel_index(cells, GRID_SHAPE)
    wi, wo = directions_of(*centre_angles(i, j, k), phi_h=rng.uniform(-3, 3, cells.size))
    got = g.lookup_nearest(index_table, wi, wo)
    np.testing.assert_array_equal(got, np.stack([i, j, k], axis=-1))
    # leading shape is kept
    got = g.lookup_nearest(index_table, wi[:12].reshape(3, 4, 3), wo[:12].reshape(3, 4, 3))
    assert got.shape == (3, 4, 3)


def test_lookup_nearest_equals_direct_indexing_of_a_generated_table(merl_table):
    table = merl_table("dark-red-paint")
    rng = np.random.default_rng(5)
    wi, wo = hemisphere(rng, 20_000), hemisphere(rng, 20_000)
    th, _, td, pd = g.half_diff_from_io(wi, wo)
    # the reader's formula, written out independently of cell_index
    pd = np.where(pd < 0, pd + math.pi, pd)
    i = np.minimum((np.sqrt(th / HALF_PI) * 90).astype(int), 89)
    j = np.minimum((td / HALF_PI * 90).astype(int), 89)
    k = np.minimum((pd / math.pi * 180).astype(int), 179)
    np.testing.assert_array_equal(g.lookup_nearest(table, wi, wo), table[i, j, k])


def test_lookup_trilinear_is_exact_at_grid_angles(random_table):
    # Grid angles lie on cell boundaries, where the continuous coordinate comes
    # back as index - 1e-9 or so: the result is the cell's value up to that.
    # Cells with theta_h = 0 (i = 0) have no defined phi_h, and cells with
    # theta_d = 0 (j = 0) no defined phi_d, so an arbitrary phi_h cannot be
    # recovered from their directions; they are checked apart below.
    rng = np.random.default_rng(6)
    mask = g.geometric_valid_mask().copy()
    mask[0, :, :] = mask[:, 0, :] = False
    cells = rng.choice(np.flatnonzero(mask), 20_000, replace=False)
    wi, wo = directions_of(*cell_angles(cells), phi_h=rng.uniform(-3, 3, cells.size))
    expected = random_table.reshape(-1, 3)[cells]
    np.testing.assert_allclose(g.lookup_trilinear(random_table, wi, wo), expected, rtol=1e-7)
    # theta_h = 0 with phi_h = 0: h is the normal, half_diff_from_io gives phi_h = 0 back
    cells = np.ravel_multi_index(np.indices((1, 89, 180)).reshape(3, -1) + [[0], [1], [0]], GRID_SHAPE)
    wi, wo = directions_of(*cell_angles(cells), phi_h=0.0)
    expected = random_table.reshape(-1, 3)[cells]
    np.testing.assert_allclose(g.lookup_trilinear(random_table, wi, wo), expected, rtol=1e-7)


def grid_point(ci, cj, ck, phi_h=0.7):
    """Directions at continuous index coordinates (ci, cj, ck)."""
    return directions_of((ci / 90) ** 2 * HALF_PI, cj / 90 * HALF_PI, ck / 180 * math.pi, phi_h)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_lookup_trilinear_is_linear_between_two_cells(random_table, axis):
    t = random_table
    cell = np.array([30, 20, 50])
    for f in (0.25, 0.5, 0.8):
        coord = cell.astype(float)
        coord[axis] += f
        nxt = cell.copy()
        nxt[axis] += 1
        expected = (1 - f) * t[tuple(cell)] + f * t[tuple(nxt)]
        got = g.lookup_trilinear(t, *grid_point(*coord))
        np.testing.assert_allclose(got, expected, rtol=1e-9)


def test_lookup_trilinear_follows_the_sqrt_warp(random_table):
    # halfway in the warped theta_h coordinate is not halfway in angle
    t = random_table
    lo, hi = t[10, 20, 50], t[11, 20, 50]
    theta = (10.5 / 90) ** 2 * HALF_PI
    got = g.lookup_trilinear(t, *directions_of(theta, 20 / 90 * HALF_PI, 50 / 180 * math.pi))
    np.testing.assert_allclose(got, 0.5 * (lo + hi), rtol=1e-9)


def test_lookup_trilinear_full_corner_weights(random_table):
    t = random_table
    (i, j, k), (fi, fj, fk) = (40, 30, 100), (0.2, 0.7, 0.4)
    expected = np.zeros(3)
    for di, dj, dk in np.ndindex(2, 2, 2):
        w = (fi if di else 1 - fi) * (fj if dj else 1 - fj) * (fk if dk else 1 - fk)
        expected += w * t[i + di, j + dj, k + dk]
    got = g.lookup_trilinear(t, *grid_point(i + fi, j + fj, k + fk))
    np.testing.assert_allclose(got, expected, rtol=1e-9)


def test_lookup_trilinear_wraps_phi_d(random_table):
    t = random_table
    expected = 0.5 * t[30, 20, 179] + 0.5 * t[30, 20, 0]
    got = g.lookup_trilinear(t, *grid_point(30, 20, 179.5))
    np.testing.assert_allclose(got, expected, rtol=1e-9)
    # the same point reached with phi_d just below 0 (folded by +pi)
    got = g.lookup_trilinear(t, *grid_point(30, 20, -0.5))
    np.testing.assert_allclose(got, expected, rtol=1e-9)


def test_lookup_trilinear_ignores_missing_neighbours(random_table):
    t = np.array(random_table)
    t[30, 21, 50] = -1.0
    # between a measured and a missing cell: the measured value alone
    got = g.lookup_trilinear(t, *grid_point(30, 20.25, 50))
    np.testing.assert_allclose(got, t[30, 20, 50], rtol=1e-9)
    # in 3-D: remaining weights renormalised
    (i, j, k), (fi, fj, fk) = (30, 20, 50), (0.3, 0.6, 0.1)
    t[31, 20, 51] = -1.0
    total, weight = np.zeros(3), 0.0
    for di, dj, dk in np.ndindex(2, 2, 2):
        w = (fi if di else 1 - fi) * (fj if dj else 1 - fj) * (fk if dk else 1 - fk)
        if np.all(t[i + di, j + dj, k + dk] >= 0):
            total += w * t[i + di, j + dj, k + dk]
            weight += w
    got = g.lookup_trilinear(t, *grid_point(i + fi, j + fj, k + fk))
    np.testing.assert_allclose(got, total / weight, rtol=1e-9)
    # all eight neighbours missing: -1
    t[30:32, 20:22, 50:52] = -1.0
    got = g.lookup_trilinear(t, *grid_point(i + fi, j + fj, k + fk))
    np.testing.assert_array_equal(got, [-1.0, -1.0, -1.0])


def test_lookup_trilinear_measured_near_the_horizon(random_table):
    # every direction pair above the horizon gets a measured (>= 0) value
    rng = np.random.default_rng(8)
    wi, wo = hemisphere(rng, 20_000), hemisphere(rng, 20_000)
    got = g.lookup_trilinear(random_table, wi, wo)
    assert got.shape == (20_000, 3)
    assert np.all(got >= 0.5) and np.all(got <= 1.5)
