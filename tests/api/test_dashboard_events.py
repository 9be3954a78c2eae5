"""The dashboard's event stream on a real server: a bounded document, whatever the robots."""

from __future__ import annotations

import json

import httpx

from service.api.routes_dashboard import MAX_ROBOTS
from tests.api.servers import ThreadServer, walk


def _first_state(client: httpx.Client) -> dict[str, object]:
    with client.stream("GET", "/events", timeout=30.0) as events:
        for line in events.iter_lines():
            if line.startswith("data: "):
                doc: dict[str, object] = json.loads(line.removeprefix("data: "))
                return doc
    raise AssertionError("the stream ended without a state event")


def test_a_state_event_shows_at_most_max_robots_and_counts_them_all(server: ThreadServer, client: httpx.Client) -> None:
    """Robot ids come from clients: an event listing every id ever seen would grow without bound."""
    rows = [{**row, "robot_id": f"r{i}"} for i, row in enumerate(walk(MAX_ROBOTS + 50))]
    assert client.post("/observations", json={"observations": rows}).status_code == 202
    doc = _first_state(client)
    robots = doc["robots"]
    assert isinstance(robots, list) and len(robots) == MAX_ROBOTS
    assert doc["n_robots"] == MAX_ROBOTS + 50
