"""The onboard observation builder writes exactly what the trainer's batched encoder writes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.contract.observation import TruckObservation, encode, encode_for_truck
from onboard.contract.site import load_site

SITES = ("default", "three-trucks", "two-bottlenecks")


@settings(max_examples=200, deadline=None)
@given(site_name=st.sampled_from(SITES), data=st.data())
def test_in_place_build_equals_batched_encode(site_name: str, data: st.DataObject) -> None:
    site = load_site(site_name)
    n, c, target = site.n_trucks, site.graph.n_cells, site.task.target_loads
    cells = data.draw(st.lists(st.integers(0, c - 1), min_size=n, max_size=n))
    loaded = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    service = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    remaining = data.draw(st.integers(0, target))
    want = encode(np.asarray(cells), np.asarray(loaded), np.asarray(service), np.asarray(remaining), target, c)
    for truck in range(n):
        enc = TruckObservation(truck, n, c, target)
        enc.build([0] * n, [True] * n, [True] * n, target)  # a stale observation first: build must overwrite it
        got = enc.build(cells, loaded, service, remaining)
        np.testing.assert_array_equal(got, want[truck])
        assert got.dtype == np.float32
        np.testing.assert_array_equal(encode_for_truck(truck, cells, loaded, service, remaining, site), want[truck])


def test_build_writes_into_the_given_buffer_and_refuses_bad_input() -> None:
    site = load_site("default")
    n, c = site.n_trucks, site.graph.n_cells
    buf = np.full(n * (c + 2) + 1, 7.0, dtype=np.float32)
    enc = TruckObservation(0, n, c, site.task.target_loads, out=buf)
    assert enc.build([1, 2], [False, True], [False, False], 4) is buf
    assert buf.sum() == pytest.approx(3.0 + 4 / site.task.target_loads)
    with pytest.raises(ValueError, match="cells: truck 1 is in cell"):
        enc.build([1, c], [False, False], [False, False], 4)
    with pytest.raises(ValueError, match="out: expected"):
        TruckObservation(0, n, c, 8, out=np.zeros(3, dtype=np.float32))
    with pytest.raises(ValueError, match="truck: 2"):
        TruckObservation(2, n, c, 8)
