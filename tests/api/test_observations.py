"""Ingest and the read-only routes: observations, robots, world, health, metrics, OpenAPI."""

from __future__ import annotations

import math

import httpx
import numpy as np

from service.core.world import paper_world
from tests.api.servers import survey, walk


def test_post_one_and_a_batch_then_read_back(client: httpx.Client) -> None:
    one = survey(1, robot="alpha")[0]
    r = client.post("/observations", json=one)
    assert r.status_code == 202 and r.json() == {"accepted": 1}
    batch = walk(5, robot="beta")
    r = client.post("/observations", json={"observations": batch})
    assert r.status_code == 202 and r.json() == {"accepted": 5}

    rows = client.get("/observations").json()["observations"]
    assert len(rows) == 6
    assert [r["robot_id"] for r in rows] == ["beta"] * 5 + ["alpha"]  # newest first
    alpha = client.get("/observations", params={"robot": "alpha"}).json()["observations"]
    assert len(alpha) == 1 and alpha[0]["t"] == one["t"]
    assert np.allclose(alpha[0]["bearings"], one["bearings"])
    assert alpha[0]["cell"] == paper_world().cell_of((one["position"]["x"], one["position"]["y"]))[0]
    assert alpha[0]["source"] == "rest"
    assert len(client.get("/observations", params={"limit": 2}).json()["observations"]) == 2

    robots = {r["robot_id"]: r for r in client.get("/robots").json()["robots"]}
    assert robots["alpha"]["n_observations"] == 1 and robots["beta"]["n_observations"] == 5
    assert robots["alpha"]["alive"] is False and robots["alpha"]["last_seen"] > 0


def test_degrees_are_stored_as_radians(client: httpx.Client) -> None:
    client.post("/observations", json={"robot_id": "d", "bearings": [90.0, -90.0, 180.0, None], "unit": "deg"})
    row = client.get("/observations", params={"robot": "d"}).json()["observations"][0]
    assert np.allclose(row["bearings"][:3], [math.pi / 2, -math.pi / 2, -math.pi])
    assert row["bearings"][3] is None


def test_labelled_observations_update_the_active_model_online(tclient: httpx.Client) -> None:
    version = tclient.get("/models").json()["active"]
    before = tclient.get(f"/models/{version}/report").json()
    tclient.post("/observations", json={"observations": survey(14, seed=9)})  # 210 >= snapshot_every_n (200)
    after = tclient.get(f"/models/{version}/report").json()
    assert after["online_observations"] == before.get("online_observations", 0) + 210
    assert sum(after["live_counts"]) == sum(before["live_counts"]) + 210
    assert tclient.get("/models").json()["active"] == version  # online updates keep the version


def test_world_health_ready(client: httpx.Client) -> None:
    world = client.get("/world").json()
    assert world["name"] == "paper" and (world["rows"], world["cols"]) == (5, 3)
    assert len(world["landmarks"]) == 4 and len(world["cell_centres"]) == 15
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"ready": True, "model_version": None}


def test_metrics_count_requests_ingest_and_model(client: httpx.Client) -> None:
    client.post("/observations", json={"observations": walk(3)})
    client.get("/models/7/report")
    client.get("/openapi.json")
    client.get("/no/such/route")
    text = client.get("/metrics").text
    assert 'bearloc_http_requests_total{method="GET",route="/openapi.json",status="200"} 1.0' in text
    assert 'bearloc_http_requests_total{method="GET",route="unmatched",status="404"} 1.0' in text
    assert 'bearloc_observations_ingested_total{source="rest"} 3.0' in text
    assert 'bearloc_http_requests_total{method="POST",route="/observations",status="202"} 1.0' in text
    assert 'bearloc_http_requests_total{method="GET",route="/models/{version}/report",status="404"} 1.0' in text
    assert 'bearloc_http_request_duration_seconds_count{method="POST",route="/observations"} 1.0' in text
    assert 'bearloc_model_version{site="paper"} 0.0' in text


def test_openapi_documents_the_hand_parsed_bodies(client: httpx.Client) -> None:
    doc = client.get("/openapi.json").json()
    schemas = doc["components"]["schemas"]
    for name in ("Observation", "ObservationBatch", "LocalizeQuery", "LocalizeBatch", "Estimate", "DistanceQuery"):
        assert name in schemas, name
    body = doc["paths"]["/localize"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert {"$ref": "#/components/schemas/LocalizeBatch"} in body["oneOf"]
    assert client.get("/docs").status_code == 200


#: what each operation must document besides its own answers: 401 (API key), 413 (body limit), 503 (store)
OUTER_ANSWERS = {
    ("post", "/observations"): {"401", "413", "503"},
    ("get", "/observations"): {"503"},
    ("get", "/robots"): {"503"},
    ("get", "/readyz"): {"503"},
    ("get", "/models"): {"503"},
    ("post", "/models/train"): {"401", "413", "503"},
    ("post", "/models/rollback"): {"401", "503"},
    ("post", "/models/{version}/activate"): {"401", "503"},
    ("delete", "/models/{version}"): {"401", "503"},
    ("get", "/models/{version}/report"): {"503"},
    ("get", "/models/{version}/som"): {"503"},
    ("post", "/localize"): {"413"},
    ("post", "/distance"): {"413"},
}


def test_openapi_lists_the_answers_given_outside_the_routes(client: httpx.Client) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for (method, path), codes in OUTER_ANSWERS.items():
        documented = set(paths[path][method]["responses"])
        assert codes <= documented, (method, path, codes - documented)
    for method, path in (("post", "/localize"), ("post", "/distance"), ("get", "/world")):
        assert not {"401", "503"} & set(paths[path][method]["responses"]), (method, path)  # open, no store
