"""Map-matching: cell centres, the half-unit rule, off-map, hysteresis, and a brute-force reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from onboard.contract.site import SHIPPED, Site, load_site, parse_site
from onboard.estimation.mapmatch import OFF_MAP, MapMatcher

DEFAULT = load_site("default")
SITES = {name: load_site(name) for name in SHIPPED}
UNBOUNDED = {name: MapMatcher(site, off_map_m=math.inf) for name, site in SITES.items()}


def edge_point(site: Site, edge: int, progress: float, offset_m: float = 0.0) -> tuple[float, float]:
    """The point ``progress`` units along ``edge``, pushed ``offset_m`` to its left, in metres."""
    e = site.edges[edge]
    a = np.asarray(site.nodes[site.node_index[e.a]].xy) * site.scale_m
    b = np.asarray(site.nodes[site.node_index[e.b]].xy) * site.scale_m
    d = (b - a) / np.linalg.norm(b - a)
    p = a + (b - a) * (progress / e.length) + offset_m * np.array([-d[1], d[0]])
    return float(p[0]), float(p[1])


def reference_cell(site: Site, x: float, y: float) -> tuple[int, float, float]:
    """Plain-Python rule: nearest edge by projection, cell by progress; plus the runner-up distance."""
    g = site.graph
    dists = []
    for e_i, e in enumerate(site.edges):
        a = np.asarray(site.nodes[site.node_index[e.a]].xy) * site.scale_m
        b = np.asarray(site.nodes[site.node_index[e.b]].xy) * site.scale_m
        t = float(np.clip(np.dot([x, y] - a, b - a) / np.dot(b - a, b - a), 0, 1))
        dists.append((float(np.linalg.norm(a + t * (b - a) - [x, y])), e_i, t * e.length))
    dists.sort()
    d, e_i, u = dists[0]
    length = site.edges[e_i].length
    chain = g.edge_cells[e_i]
    if u < 0.5:
        cell = chain[0]
    elif u > length - 0.5:
        cell = chain[-1]
    else:
        cell = chain[round(u)]
    return cell, d, dists[1][0] - d


@pytest.mark.parametrize("name", SHIPPED)
def test_every_cell_centre_matches_its_cell(name: str) -> None:
    site = load_site(name)
    m = MapMatcher(site)
    for c, (x, y) in enumerate(site.graph.cell_xy * site.scale_m):
        r = m.locate(float(x), float(y))
        assert r.cell == c, site.graph.cell_name(site, c)
        assert r.distance_m == pytest.approx(0.0, abs=1e-9)


def test_half_unit_rule_and_progress() -> None:
    m = MapMatcher(DEFAULT)
    g = DEFAULT.graph
    single = 2  # J1 ==5== J2
    chain = g.edge_cells[single]
    assert m.locate(*edge_point(DEFAULT, single, 0.45)).cell == chain[0]  # J1
    assert m.locate(*edge_point(DEFAULT, single, 0.55)).cell == chain[1]
    assert m.locate(*edge_point(DEFAULT, single, 2.4)).cell == chain[2]
    assert m.locate(*edge_point(DEFAULT, single, 4.6)).cell == chain[-1]  # J2
    r = m.locate(*edge_point(DEFAULT, single, 3.2, offset_m=0.1))
    assert (r.cell, r.edge) == (chain[3], single)
    assert r.progress == pytest.approx(3.2)
    assert r.distance_m == pytest.approx(0.1)
    short = 0  # P -1- D: no interior cells
    assert m.locate(*edge_point(DEFAULT, short, 0.6)).cell == g.edge_cells[short][-1]


def test_off_the_map_beyond_the_configured_distance() -> None:
    m = MapMatcher(DEFAULT, off_map_m=0.4, hysteresis_m=0.05)
    assert m.locate(*edge_point(DEFAULT, 2, 2.0, offset_m=0.39)).on_map
    far = m.locate(*edge_point(DEFAULT, 2, 2.0, offset_m=0.41))
    assert far.cell == OFF_MAP and not far.on_map
    assert m.locate(4.5, 5.0).cell == OFF_MAP
    # leaving and coming back obey the hysteresis margin too
    m.match(*edge_point(DEFAULT, 2, 2.0))
    assert m.match(*edge_point(DEFAULT, 2, 2.0, offset_m=0.38)).on_map
    assert not m.match(*edge_point(DEFAULT, 2, 2.0, offset_m=0.42)).on_map
    assert not m.match(*edge_point(DEFAULT, 2, 2.0, offset_m=0.37)).on_map  # not back yet
    assert m.match(*edge_point(DEFAULT, 2, 2.0, offset_m=0.3)).on_map


def test_hysteresis_stops_flicker_on_a_boundary() -> None:
    rng = np.random.default_rng(0)
    m = MapMatcher(DEFAULT)  # hysteresis 0.1 m at scale 1
    chain = DEFAULT.graph.edge_cells[2]
    start = m.match(*edge_point(DEFAULT, 2, 2.3)).cell
    assert start == chain[2]
    raw, held = set(), set()
    for _ in range(200):  # standing on the 2|3 boundary, fix noise 3 cm
        x, y = edge_point(DEFAULT, 2, 2.5 + rng.normal(0, 0.03), rng.normal(0, 0.03))
        raw.add(m.locate(x, y).cell)
        held.add(m.match(x, y).cell)
    assert raw == {chain[2], chain[3]}  # the boundary really is noisy
    assert held == {chain[2]}
    assert m.match(*edge_point(DEFAULT, 2, 2.65)).cell == chain[3]  # clear of the margin: switches
    assert m.match(*edge_point(DEFAULT, 2, 2.45)).cell == chain[3]  # and now holds the other way


def test_a_jump_switches_immediately() -> None:
    m = MapMatcher(DEFAULT)
    assert m.match(0.0, 0.0).cell == DEFAULT.node_index["P"]
    assert m.match(9.0, 0.05).cell == DEFAULT.node_index["Q"]
    m.reset()
    assert m.cell == OFF_MAP


def test_scale_is_honoured() -> None:
    data = DEFAULT.canonical() | {"scale_m": 0.1}
    small = parse_site(data)
    m = MapMatcher(small)
    assert m.off_map_m == pytest.approx(0.05)
    j2 = small.node_index["J2"]
    assert m.locate(0.7, 0.0).cell == j2
    assert m.locate(0.7, 0.06).cell == OFF_MAP


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(SHIPPED), st.floats(-1.0, 12.0), st.floats(-6.0, 1.0))
def test_matches_the_brute_force_rule(name: str, x: float, y: float) -> None:
    cell, d, margin = reference_cell(SITES[name], x, y)
    assume(margin > 1e-6)  # two edges equally near: either answer is right
    r = UNBOUNDED[name].locate(x, y)
    u_frac = (r.progress + 0.5) % 1.0
    assume(min(u_frac, 1 - u_frac) > 1e-6)  # exactly on a cell boundary
    assert r.cell == cell
    assert r.distance_m == pytest.approx(d, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(SHIPPED), st.integers(0, 2**32 - 1), st.sampled_from([0.01, 0.1, 0.4]))
def test_the_broad_phase_grid_gives_what_measuring_every_piece_gives(name: str, seed: int, step_m: float) -> None:
    """A walk on and off the flow lines: the grid matcher and the full pass agree on every match (cell,
    hysteresis held or not, edge, progress, distance) and every locate."""
    site = SITES[name]
    grid, full = MapMatcher(site), MapMatcher(site, broad_phase=False)
    assert grid._buckets and not full._buckets
    rng = np.random.default_rng(seed)
    xy = site.graph.cell_xy * site.scale_m
    x, y = xy[rng.integers(len(xy))]
    for _ in range(60):
        x, y = float(x + rng.normal(0, step_m)), float(y + rng.normal(0, step_m))
        if rng.random() < 0.05:  # a jump, sometimes far off the map
            x, y = xy[rng.integers(len(xy))] + rng.normal(0, 1.0, size=2) * site.scale_m
            x, y = float(x), float(y)
        a, b = grid.match(x, y), full.match(x, y)
        assert (a.cell, a.edge) == (b.cell, b.edge)
        assert a.progress == pytest.approx(b.progress, abs=1e-9)
        assert a.distance_m == pytest.approx(b.distance_m, abs=1e-9)
        la, lb = grid.locate(x, y), full.locate(x, y)
        assert (la.cell, la.edge) == (lb.cell, lb.edge)
        assert la.distance_m == pytest.approx(lb.distance_m, abs=1e-9)
