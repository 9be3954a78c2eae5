"""ZenohClient against the real service's zenoh node (loopback, multicast scouting off)."""

from __future__ import annotations

import pytest
import zenoh

from client.errors import InvalidInputError, NotReadyError, TransportError
from client.http import HttpClient
from client.zenoh_client import ZenohClient
from client.zenoh_config import config_dict, session_config
from service import wire
from sim_robot.publisher import RobotLink
from tests.client.test_http_client import centre_bearings
from tests.e2e.harness import ServiceThread, free_port, wait_for


def test_zenoh_and_http_give_the_same_answer(trained: ServiceThread) -> None:
    query = wire.LocalizeQuery(bearings=centre_bearings(7), metric="mahalanobis", robot_id="q1")
    with ZenohClient([trained.zenoh_endpoint]) as zc, HttpClient(trained.url) as http:
        via_zenoh = zc.localize(query)
        assert via_zenoh == http.localize(query)
        assert via_zenoh.cell == 7 and via_zenoh.robot_id == "q1"
        assert [e.cell for e in zc.localize_batch([query, wire.LocalizeQuery(bearings=centre_bearings(3))])] == [7, 3]
        assert zc.models() == http.models()
        d = zc.distance(centre_bearings(1), centre_bearings(15))
        assert d.distance > 0 and d.path


def test_reply_err_becomes_the_matching_exception(trained: ServiceThread, fresh: ServiceThread) -> None:
    with ZenohClient([trained.zenoh_endpoint]) as zc, pytest.raises(InvalidInputError) as wrong:
        zc.localize([0.1, 0.2, 0.3])
    assert wrong.value.field == "bearings" and "4" in wrong.value.reason
    with ZenohClient([fresh.zenoh_endpoint]) as zc, pytest.raises(NotReadyError):
        zc.localize(centre_bearings(1))


def test_estimate_stream_receives_what_the_service_publishes(trained: ServiceThread) -> None:
    obs = wire.Observation(robot_id="streamer", bearings=centre_bearings(5), t=12.5)
    with ZenohClient([trained.zenoh_endpoint]) as zc, RobotLink("streamer", [trained.zenoh_endpoint]) as robot:
        mine = zc.subscribe_estimates("streamer")
        everyone = zc.subscribe_estimates()
        # subscriptions take a moment to reach the service: publish until the first estimate comes back
        got = wait_for(lambda: (robot.publish(obs), mine.get(timeout=0.2))[1], "an estimate on the stream")
        assert got.robot_id == "streamer" and got.t == 12.5 and got.cell == 5
        assert wait_for(lambda: everyone.get(timeout=0.2), "the same estimate on the wildcard stream").cell == 5


def test_no_service_means_a_transport_error() -> None:
    with ZenohClient([f"tcp/127.0.0.1:{free_port()}"], timeout=0.5) as zc, pytest.raises(TransportError):
        zc.models()


def test_client_configs_never_scout_by_multicast() -> None:
    for mode in ("peer", "client"):
        cfg = config_dict(["tcp/127.0.0.1:7447"], mode=mode)  # type: ignore[arg-type]
        assert cfg["scouting"]["multicast"]["enabled"] is False
        assert cfg["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert config_dict([], mode="peer")["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert "listen" not in config_dict([], mode="client")
    with pytest.raises(ValueError):
        config_dict([], username="u")


def test_a_malformed_endpoint_is_a_transport_error() -> None:
    with pytest.raises(TransportError) as err:
        ZenohClient(["garbage"])
    assert "garbage" in str(err.value) and ".rs:" not in str(err.value)


def test_zenohs_own_timeout_is_a_transport_error_not_a_refusal(fresh: ServiceThread) -> None:
    """A queryable that never answers: zenoh ends the get with its own error reply ("Timeout"), which is no
    answer from the service, so no ServiceError with a made-up status."""
    silent = f"tcp/127.0.0.1:{free_port()}"
    with (
        zenoh.open(session_config([], [silent])) as other,
        ZenohClient([fresh.zenoh_endpoint, silent], prefix="silent", timeout=0.5) as zc,
    ):
        held: list[object] = []
        queryable = other.declare_queryable("silent/models", held.append)  # keeps every query, answers none
        try:
            with pytest.raises(TransportError) as err:
                zc.models()
            assert "silent/models" in str(err.value)
        finally:
            held.clear()
            queryable.undeclare()
