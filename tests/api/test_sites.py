"""Sites over REST on a real server: two sites at once, each its own data and models; every refusal of a site.

The lab (:mod:`tests.site_data`: 6 x 4 m, 8 x 12 cells, five landmarks, one
of them with unknown x/y) is added with ``POST /sites`` next to the shipped
``paper`` site.  What one site is sent never changes another's answers, byte
for byte; a site's model is the one its data alone would give; both forms of
bearings (array in the site's order, object by landmark id) give the same
answers; and every bad request is refused with the field at fault.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.api.servers import ThreadServer, settings_for, survey
from tests.site_data import LAB_DOC, LAB_MODEL, by_id, lab_bearings, lab_survey, site_doc

PAPER_IDS = ["L1", "L2", "L3", "L4"]


def _settings(db: Path, **overrides: Any) -> Any:
    return settings_for(db, model=LAB_MODEL, **overrides)


def _ok(r: httpx.Response, status: int = 200) -> httpx.Response:
    assert r.status_code == status, r.text
    return r


def _train(c: httpx.Client, prefix: str) -> dict[str, Any]:
    body: dict[str, Any] = _ok(c.post(f"{prefix}/models/train", json={})).json()
    return body


def _error(r: httpx.Response, status: int) -> dict[str, Any]:
    """The one error of a refusal with ``status``."""
    assert r.status_code == status, r.text
    (detail,) = r.json()["detail"]
    return dict(detail)


def _without_created(body: Any) -> Any:
    """A models list or report with the creation times taken out (they differ between two trainings)."""
    if isinstance(body, dict):
        return {k: _without_created(v) for k, v in body.items() if k != "created"}
    if isinstance(body, list):
        return [_without_created(v) for v in body]
    return body


def _paper_queries() -> list[dict[str, Any]]:
    return [{"bearings": o["bearings"]} for o in survey(1, seed=11)]


def _lab_queries() -> list[dict[str, Any]]:
    return [{"bearings": b} for b in lab_bearings(40)]


def _answers(c: httpx.Client, prefix: str, queries: list[dict[str, Any]]) -> list[bytes]:
    """The bodies of what a site answers: each query alone, the batch, its models, world and robots."""
    bodies = [_ok(c.post(f"{prefix}/localize", json=q)).content for q in queries[:5]]
    bodies.append(_ok(c.post(f"{prefix}/localize", json={"queries": queries})).content)
    for path in ("/models", "/world", "/robots"):
        bodies.append(_ok(c.get(prefix + path)).content)
    return bodies


@pytest.fixture
def two(tmp_path: Path) -> Iterator[httpx.Client]:
    """A server with paper and the lab, each trained on its own survey."""
    with ThreadServer(_settings(tmp_path / "bearloc.db")) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        _ok(c.post("/sites", json=LAB_DOC), 201)
        _ok(c.post("/observations", json={"observations": survey(10)}), 202)
        _ok(c.post("/sites/lab/observations", json={"observations": lab_survey(6)}), 202)
        _train(c, "")
        _train(c, "/sites/lab")
        yield c


# -- two sites at once -----------------------------------------------------------------------


def test_posting_to_the_lab_leaves_paper_unchanged_byte_for_byte(two: httpx.Client) -> None:
    before = _answers(two, "", _paper_queries())
    before_prefixed = _answers(two, "/sites/paper", _paper_queries())
    _ok(two.post("/sites/lab/observations", json={"observations": lab_survey(3, seed=5, robot="r2")}), 202)
    _train(two, "/sites/lab")
    _ok(two.post("/sites/lab/observations", json={"robot_id": "r3", "bearings": lab_bearings(1)[0]}), 202)
    assert _answers(two, "", _paper_queries()) == before
    assert _answers(two, "/sites/paper", _paper_queries()) == before_prefixed == before


def test_posting_to_paper_leaves_the_lab_unchanged_byte_for_byte(two: httpx.Client) -> None:
    before = _answers(two, "/sites/lab", _lab_queries())
    _ok(two.post("/observations", json={"observations": survey(3, seed=9, robot="r2")}), 202)  # online updates
    _train(two, "")
    _ok(two.post("/models/rollback"))
    assert _answers(two, "/sites/lab", _lab_queries()) == before


def test_versions_are_numbered_per_site(two: httpx.Client) -> None:
    assert [m["version"] for m in two.get("/models").json()["models"]] == [1]
    assert _train(two, "/sites/lab")["version"] == 2
    assert _train(two, "/sites/lab")["version"] == 3
    assert [m["version"] for m in two.get("/sites/lab/models").json()["models"]] == [1, 2, 3]
    assert [m["version"] for m in two.get("/sites/paper/models").json()["models"]] == [1]
    assert _train(two, "")["version"] == 2


def test_each_site_stores_only_its_own_observations(two: httpx.Client) -> None:
    paper = two.get("/observations", params={"limit": 1000}).json()["observations"]
    lab = two.get("/sites/lab/observations", params={"limit": 1000}).json()["observations"]
    assert len(paper) == 150 and all(len(o["bearings"]) == 4 for o in paper)
    assert len(lab) == 96 * 6 and all(len(o["bearings"]) == 5 for o in lab)


def test_a_sites_model_is_the_one_its_data_alone_gives(two: httpx.Client, tmp_path: Path) -> None:
    """The lab's data sent to a fresh service serving the lab alone (as its default site) trains the same model:
    the same models list, report and answers, byte for byte, creation times aside."""
    shared_models = two.get("/sites/lab/models").json()
    shared_report = two.get("/sites/lab/models/1/report").json()
    shared = _answers(two, "/sites/lab", _lab_queries())[:6]
    settings = _settings(tmp_path / "alone" / "bearloc.db", sites=[LAB_DOC], default_site="lab")
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        _ok(c.post("/observations", json={"observations": lab_survey(6)}), 202)
        _train(c, "")
        assert _without_created(c.get("/models").json()) == _without_created(shared_models)
        assert _without_created(c.get("/models/1/report").json()) == _without_created(shared_report)
        assert _answers(c, "", _lab_queries())[:6] == shared
        assert _answers(c, "/sites/lab", _lab_queries())[:6] == shared
    assert shared_report["accuracy"]["naive_bayes"] > 0.5, shared_report["accuracy"]  # a model that localizes


# -- both forms of bearings ------------------------------------------------------------------


def test_bearings_by_landmark_id_answer_as_the_array_form(two: httpx.Client) -> None:
    arrays = lab_bearings(6, seed=3)
    for b in arrays:
        assert two.post("/sites/lab/localize", json={"bearings": by_id(b)}).content == (
            _ok(two.post("/sites/lab/localize", json={"bearings": b})).content
        )
    mixed = [{"bearings": by_id(b) if i % 2 else b, "metric": "euclidean"} for i, b in enumerate(arrays)]
    as_arrays = [{"bearings": b, "metric": "euclidean"} for b in arrays]
    got = _ok(two.post("/sites/lab/localize", json={"queries": mixed})).content
    assert got == _ok(two.post("/sites/lab/localize", json={"queries": as_arrays})).content
    # an id left out is the same as null (unseen), and the order of the ids does not matter
    seen = {"tag-4": arrays[0][3], "tag-1": arrays[0][0]}
    with_nulls = [arrays[0][0], None, None, arrays[0][3], None]
    assert two.post("/sites/lab/localize", json={"bearings": seen}).content == (
        _ok(two.post("/sites/lab/localize", json={"bearings": with_nulls})).content
    )
    paper = survey(1, seed=4)[0]["bearings"]
    assert two.post("/localize", json={"bearings": by_id(paper, PAPER_IDS), "unit": "rad"}).content == (
        _ok(two.post("/localize", json={"bearings": paper})).content
    )


def test_observations_by_landmark_id_are_stored_as_the_array_form(two: httpx.Client) -> None:
    b = lab_bearings(2, seed=8)
    _ok(two.post("/sites/lab/observations", json={"robot_id": "arr", "bearings": b[0], "t": 1.0}), 202)
    _ok(two.post("/sites/lab/observations", json={"robot_id": "obj", "bearings": by_id(b[0]), "t": 1.0}), 202)
    batch = [{"robot_id": "obj", "bearings": by_id(b[1]), "t": 2.0, "cell": 5}]
    _ok(two.post("/sites/lab/observations", json={"observations": batch}), 202)
    rows = {(o["robot_id"], o["t"]): o for o in two.get("/sites/lab/observations").json()["observations"]}
    assert rows[("obj", 1.0)]["bearings"] == rows[("arr", 1.0)]["bearings"]
    assert rows[("obj", 2.0)]["cell"] == 5 and len(rows[("obj", 2.0)]["bearings"]) == 5


def test_distance_with_bearings_by_landmark_id_is_the_array_forms(two: httpx.Client) -> None:
    a, b = lab_bearings(2, seed=12)
    want = _ok(two.post("/sites/lab/distance", json={"a": a, "b": b})).content
    assert two.post("/sites/lab/distance", json={"a": by_id(a), "b": by_id(b)}).content == want
    assert two.post("/sites/lab/distance", json={"a": by_id(a), "b": b}).content == want


def test_an_unknown_landmark_id_is_a_422_naming_it(two: httpx.Client) -> None:
    bad = {"tag-1": 0.1, "tag-9": 0.2}
    cases = [
        ("/sites/lab/localize", {"bearings": bad}, ["body", "bearings", "tag-9"]),
        ("/sites/lab/localize", {"queries": [{"bearings": [0.1] * 5}, {"bearings": bad}]}, None),
        ("/sites/lab/observations", {"robot_id": "r", "bearings": bad}, ["body", "bearings", "tag-9"]),
        ("/sites/lab/observations", {"observations": [{"robot_id": "r", "bearings": bad}]}, None),
        ("/sites/lab/distance", {"a": [0.1] * 5, "b": bad}, ["body", "b", "tag-9"]),
        ("/localize", {"bearings": {"tag-1": 0.1}}, ["body", "bearings", "tag-1"]),  # paper's ids are L1..L4
    ]
    for path, body, loc in cases:
        err = _error(two.post(path, json=body), 422)
        if loc is not None:
            assert err["loc"] == loc, (path, err)
        assert "has no landmark" in err["msg"] and err["type"] == "invalid_input", err
    batch = _error(two.post("/sites/lab/localize", json={"queries": [{"bearings": [0.1] * 5}, {"bearings": bad}]}), 422)
    assert batch["loc"] == ["body", "queries", 1, "bearings", "tag-9"], batch
    obs = {"observations": [{"robot_id": "r", "bearings": [0.1] * 5}, {"robot_id": "r", "bearings": bad}]}
    stored = _error(two.post("/sites/lab/observations", json=obs), 422)
    assert stored["loc"] == ["body", "observations", 1, "bearings", "tag-9"], stored


# -- the site documents ----------------------------------------------------------------------


def test_sites_lists_every_site_and_the_default(two: httpx.Client) -> None:
    body = _ok(two.get("/sites")).json()
    assert [s["id"] for s in body["sites"]] == ["paper", "lab"] and body["default"] == "paper"
    assert _ok(two.get("/sites/lab")).json() == LAB_DOC
    assert _ok(two.get("/sites/lab/world")).json()["landmarks"] == LAB_DOC["landmarks"]
    assert _ok(two.get("/world")).json()["name"] == "paper"


def test_the_same_document_again_is_200_and_another_one_409_naming_what_differs(two: httpx.Client) -> None:
    assert _ok(two.post("/sites", json=LAB_DOC)).json() == LAB_DOC
    toml = _lab_toml()
    assert _ok(two.post("/sites", content=toml, headers={"content-type": "application/toml"})).json() == LAB_DOC
    err = _error(two.post("/sites", json=site_doc("lab", rows=6)), 409)
    assert err["type"] == "site_conflict" and "rows: 8 != 6" in err["msg"], err
    moved = {**LAB_DOC, "landmarks": [*LAB_DOC["landmarks"][:4], {"id": "tag-5", "x": 1.0, "y": 1.0}]}
    err = _error(two.post("/sites", json=moved), 409)
    assert "landmarks" in err["msg"] and "rows" not in err["msg"], err
    assert _error(two.post("/sites", json=site_doc("paper")), 409)["type"] == "site_conflict"
    assert [s["id"] for s in two.get("/sites").json()["sites"]] == ["paper", "lab"]


def _lab_toml() -> str:
    lines = ['id = "lab"\nwidth = 6.0\nheight = 4.0\nrows = 8\ncols = 12\n']
    for lm in LAB_DOC["landmarks"]:
        lines.append(f'[[landmarks]]\nid = "{lm["id"]}"\n')
        if lm["x"] is not None:
            lines.append(f"x = {lm['x']}\ny = {lm['y']}\n")
    return "".join(lines)


_LM = LAB_DOC["landmarks"]


@pytest.mark.parametrize(
    ("doc", "loc"),
    [
        (site_doc("a b"), ["body", "id"]),
        (site_doc(""), ["body", "id"]),
        (site_doc("a/b"), ["body", "id"]),
        (site_doc("x" * 65), ["body", "id"]),
        (site_doc(".."), ["body", "id"]),
        (site_doc("."), ["body", "id"]),
        ({k: v for k, v in LAB_DOC.items() if k != "id"}, ["body", "id"]),
        (site_doc("s", rows=0), ["body", "rows"]),
        (site_doc("s", cols=2.5), ["body", "cols"]),
        (site_doc("s", rows=True), ["body", "rows"]),
        (site_doc("s", rows=101, cols=100), ["body", "rows"]),
        (site_doc("s", width=0), ["body", "width"]),
        (site_doc("s", height=-1), ["body", "height"]),
        (site_doc("s", width="6"), ["body", "width"]),
        (site_doc("s", colour="red"), ["body", "colour"]),
        (site_doc("s", landmarks=[]), ["body", "landmarks"]),
        (site_doc("s", landmarks="tag-1"), ["body", "landmarks"]),
        (site_doc("s", landmarks=[{"id": f"t{i}"} for i in range(65)]), ["body", "landmarks"]),
        (site_doc("s", landmarks=[*_LM, {"id": "tag-3"}]), ["body", "landmarks", 5, "id"]),
        (site_doc("s", landmarks=[{"id": "t", "x": 1.0}]), ["body", "landmarks", 0, "x"]),
        (site_doc("s", landmarks=[{"id": "t", "y": 1.0}]), ["body", "landmarks", 0, "x"]),
        (site_doc("s", landmarks=[{"id": "t", "x": 1.0, "y": "2"}]), ["body", "landmarks", 0, "y"]),
        (site_doc("s", landmarks=[{"id": "t", "z": 1.0}]), ["body", "landmarks", 0, "z"]),
        (site_doc("s", landmarks=[{"id": "a b"}]), ["body", "landmarks", 0, "id"]),
        (site_doc("s", landmarks=[{"x": 1.0, "y": 1.0}]), ["body", "landmarks", 0, "id"]),
        (site_doc("s", landmarks=["tag-1"]), ["body", "landmarks", 0]),
        ([LAB_DOC], ["body"]),
    ],
    ids=lambda v: json.dumps(v)[:40] if not isinstance(v, list) or not all(isinstance(p, str | int) for p in v) else "",
)
def test_a_bad_site_document_is_a_422_naming_the_field(client: httpx.Client, doc: Any, loc: list[Any]) -> None:
    err = _error(client.post("/sites", json=doc), 422)
    assert err["loc"] == loc and err["type"] == "invalid_input", err
    assert [s["id"] for s in client.get("/sites").json()["sites"]] == ["paper"]


@pytest.mark.parametrize(
    ("body", "headers", "says"),
    [
        (b"", {}, "not valid JSON"),
        (b"{", {}, "not valid JSON"),
        (b"\xff\xfe", {}, "not valid JSON"),
        (b"id = ", {"content-type": "application/toml"}, "not valid TOML"),
        (b"NaN", {}, "a site document is an object"),
    ],
)
def test_a_site_document_that_does_not_parse_is_a_422(
    client: httpx.Client, body: bytes, headers: dict[str, str], says: str
) -> None:
    err = _error(client.post("/sites", content=body, headers=headers), 422)
    assert says in err["msg"] and err["loc"] == ["body"], err


def test_a_site_document_over_the_body_limit_is_a_413(tmp_path: Path) -> None:
    with ThreadServer(settings_for(tmp_path / "b.db", api={"max_body_bytes": 1024})) as srv:
        landmarks = [{"id": f"tag-{i}", "x": 1.0, "y": 2.0} for i in range(60)]
        r = httpx.post(srv.base_url + "/sites", json=site_doc("big", landmarks=landmarks))
        assert r.status_code == 413, r.text


# -- deleting a site -------------------------------------------------------------------------


def test_delete_refuses_a_site_with_observations_unless_purged(two: httpx.Client, tmp_path: Path) -> None:
    folder = tmp_path / "bearloc.sites"
    assert (folder / "lab.db").exists()
    err = _error(two.delete("/sites/lab"), 409)
    assert "holds 576 observations" in err["msg"] and "purge=true" in err["msg"], err
    assert _ok(two.get("/sites/lab/models")).json()["active"] == 1  # still served
    _ok(two.delete("/sites/lab", params={"purge": "true"}), 204)
    assert not any(p.name.startswith("lab.db") for p in folder.iterdir())
    assert "unknown site 'lab'" in _error(two.get("/sites/lab"), 404)["msg"]
    assert _error(two.delete("/sites/lab"), 404)["loc"] == ["path", "site"]
    assert [s["id"] for s in two.get("/sites").json()["sites"]] == ["paper"]
    # the id is free again: a new document under it starts with no data
    _ok(two.post("/sites", json=site_doc("lab", rows=4, cols=6)), 201)
    assert two.get("/sites/lab/observations").json()["observations"] == []
    assert two.get("/sites/lab/models").json() == {"models": [], "active": None}


def test_delete_of_an_empty_site_needs_no_purge_and_the_default_site_is_never_deleted(client: httpx.Client) -> None:
    _ok(client.post("/sites", json=site_doc("empty")), 201)
    _ok(client.delete("/sites/empty"), 204)
    assert "default site" in _error(client.delete("/sites/paper", params={"purge": "true"}), 409)["msg"]
    assert _error(client.delete("/sites/no such"), 422)["loc"] == ["path", "site"]


# -- unknown sites -------------------------------------------------------------------------


def _prefixed_routes(client: httpx.Client) -> list[tuple[str, str]]:
    paths = client.get("/openapi.json").json()["paths"]
    return [
        (method.upper(), path.replace("{site}", "nope").replace("{version}", "1"))
        for path, ops in paths.items()
        if path.startswith("/sites/{site}/")
        for method in ops
    ]


def test_every_prefixed_route_answers_404_naming_an_unknown_site(client: httpx.Client) -> None:
    routes = _prefixed_routes(client)
    # localize, distance, observations x2, models x7, world, robots, events, dashboard state
    assert len(routes) == 15, routes
    for method, path in routes:
        body = {"bearings": [0.1], "a": [0.1], "b": [0.1], "robot_id": "r"} if method == "POST" else None
        err = _error(client.request(method, path, json=body), 404)
        assert err["loc"] == ["path", "site"] and "unknown site 'nope'" in err["msg"], (method, path, err)
        assert "paper" in err["msg"], err  # the sites there are are named
    assert _error(client.get("/sites/nope"), 404)["loc"] == ["path", "site"]


def test_a_site_id_that_cannot_be_one_is_refused_at_the_path(client: httpx.Client) -> None:
    """No site can have such an id: the site-scoped routes answer 404 (unknown site: the engine is looked up
    before FastAPI reports the pattern), the document routes 422; either names ``path.site``."""
    for path in ("/sites/" + "x" * 65 + "/world", "/sites/a%20b/models", "/sites/a$b/localize", "/sites/a*/world"):
        r = client.request("POST" if path.endswith("localize") else "GET", path, json={"bearings": [0.1]})
        assert r.status_code in (404, 422) and r.json()["detail"][0]["loc"] == ["path", "site"], (path, r.text)
    for method in ("GET", "DELETE"):
        assert _error(client.request(method, "/sites/a$b"), 422)["loc"] == ["path", "site"]


# -- the API key -----------------------------------------------------------------------------


def test_adding_and_deleting_sites_need_the_api_key(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "b.db", api_key="s3cret")
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=30) as c:
        assert _error(c.post("/sites", json=LAB_DOC), 401)["type"] == "unauthorized"
        wrong = {"authorization": "Bearer nope"}
        assert c.post("/sites", json=LAB_DOC, headers=wrong).status_code == 401
        assert [s["id"] for s in c.get("/sites").json()["sites"]] == ["paper"]  # reads stay open
        key = {"authorization": "Bearer s3cret"}
        _ok(c.post("/sites", json=LAB_DOC, headers=key), 201)
        _ok(c.get("/sites/lab"))
        assert c.delete("/sites/lab").status_code == 401
        assert c.delete("/sites/lab", params={"purge": "true"}, headers=wrong).status_code == 401
        _ok(c.get("/sites/lab"))
        _ok(c.delete("/sites/lab", headers=key), 204)
        assert c.post("/sites/lab/observations", json={"robot_id": "r", "bearings": [0.1] * 5}).status_code == 401
