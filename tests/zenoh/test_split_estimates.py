"""``split_estimates`` must give exactly the bytes of serialising each estimate on its own."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from service import wire
from service.zenoh_node import split_estimates

floats = st.floats(allow_nan=False, allow_infinity=False, width=64)
probabilities = st.lists(st.floats(min_value=0.0, max_value=1.0), min_size=1, max_size=15)
estimates = st.builds(
    wire.Estimate,
    cell=st.one_of(st.none(), st.integers(min_value=1, max_value=10**6)),
    probabilities=st.one_of(st.none(), probabilities),
    position=st.one_of(st.none(), st.builds(wire.Position, x=floats, y=floats)),
    unknown=st.booleans(),
    metric=st.sampled_from(wire.MEASURES),
    model_version=st.integers(min_value=0, max_value=2**62),
    robot_id=st.one_of(st.none(), st.from_regex(wire.ROBOT_ID_PATTERN, fullmatch=True)),
    t=st.one_of(st.none(), floats),
    neuron=st.one_of(st.none(), st.integers(min_value=1, max_value=400)),
    neuron_probabilities=st.one_of(st.none(), probabilities),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(estimates, min_size=1, max_size=20))
def test_split_equals_one_dump_per_estimate(batch: list[wire.Estimate]) -> None:
    got = split_estimates(wire.EstimateBatch(estimates=batch))
    assert got == [e.model_dump_json().encode() for e in batch]
