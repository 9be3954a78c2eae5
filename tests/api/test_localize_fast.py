"""The direct ``POST /localize`` answer of ``BodyLimit`` equals the route's, errors and metrics included.

A body with ``Content-Length`` takes the fast path; the same body sent chunked
(no ``Content-Length``) goes through FastAPI's router to the route, so each
pair of requests compares the two paths on a real uvicorn server.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator

import httpx
import pytest

from service.core.world import paper_world

BEARINGS = [float(b) for b in paper_world().bearings((1.3, 2.7))]
HEADERS = {"content-type": "application/json"}


def _chunked(raw: bytes) -> Iterator[bytes]:
    yield raw[: len(raw) // 2]
    yield raw[len(raw) // 2 :]


def _both(client: httpx.Client, raw: bytes, path: str = "/localize") -> tuple[httpx.Response, httpx.Response]:
    fast = client.post(path, content=raw, headers=HEADERS)
    routed = client.post(path, content=_chunked(raw), headers=HEADERS)
    assert "content-length" in fast.request.headers and "content-length" not in routed.request.headers
    return fast, routed


@pytest.mark.parametrize(
    "body",
    [
        {"bearings": BEARINGS},
        {"bearings": BEARINGS, "metric": "euclidean", "robot_id": "r1"},
        {"bearings": [b * 57.29577951308232 for b in BEARINGS], "unit": "deg", "metric": "naive_bayes"},
        {"bearings": [BEARINGS[0], None, BEARINGS[2], None]},
        {"queries": [{"bearings": BEARINGS}, {"bearings": BEARINGS, "metric": "mahalanobis"}]},
        {"bearings": [0.1, 0.2]},
        {"bearings": BEARINGS, "metric": "cosine"},
        {"bearings": [None, None, None, None]},
        {"bearings": BEARINGS, "extra": 1},
    ],
    ids=["auto", "euclidean-robot", "degrees", "unseen", "batch", "wrong-length", "bad-metric", "none-seen", "extra"],
)
def test_fast_answer_equals_the_routed_one(tclient: httpx.Client, body: dict[str, object]) -> None:
    fast, routed = _both(tclient, json.dumps(body).encode())
    assert fast.status_code == routed.status_code
    assert fast.content == routed.content
    for header in ("content-type", "content-length"):
        assert fast.headers.get(header) == routed.headers.get(header)


@pytest.mark.parametrize(
    "raw", [b"{bearings: ", b'{"bearings": [NaN, 0.1, 0.2, 0.3]}', b""], ids=["syntax", "nan", "empty"]
)
def test_fast_path_hands_bodies_it_cannot_read_strictly_to_the_route(tclient: httpx.Client, raw: bytes) -> None:
    fast, routed = _both(tclient, raw)
    assert fast.status_code == routed.status_code == 422
    assert fast.json() == routed.json()


def _localize_count(client: httpx.Client, status: int) -> float:
    pattern = rf'bearloc_http_requests_total\{{method="POST",route="/localize",status="{status}"\}} (\S+)'
    found = re.search(pattern, client.get("/metrics").text)
    return float(found.group(1)) if found else 0.0


def test_fast_answers_are_counted_under_the_route_template(tclient: httpx.Client) -> None:
    before_ok, before_bad = _localize_count(tclient, 200), _localize_count(tclient, 422)
    raw = json.dumps({"bearings": BEARINGS}).encode()
    for _ in range(3):
        assert tclient.post("/localize", content=raw, headers=HEADERS).status_code == 200
    assert tclient.post("/localize", content=b'{"bearings": [1]}', headers=HEADERS).status_code == 422
    assert _localize_count(tclient, 200) == before_ok + 3
    assert _localize_count(tclient, 422) == before_bad + 1


def test_no_model_yet_is_answered_409_by_the_route(client: httpx.Client) -> None:
    fast, routed = _both(client, json.dumps({"bearings": BEARINGS}).encode())
    assert fast.status_code == routed.status_code == 409
    assert fast.json() == routed.json()


@pytest.mark.parametrize("path", ["/sites/paper/localize", "/sites/nowhere/localize", "/sites/a b/localize"])
def test_a_sites_localize_is_answered_the_same_either_way(tclient: httpx.Client, path: str) -> None:
    fast, routed = _both(tclient, json.dumps({"bearings": BEARINGS}).encode(), path)
    assert fast.status_code == routed.status_code
    assert fast.content == routed.content
    if path == "/sites/paper/localize":
        assert fast.content == tclient.post("/localize", json={"bearings": BEARINGS}).content
    else:
        assert fast.status_code in (404, 422)
