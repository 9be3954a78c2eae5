"""The clients and the client commands against a second site of a real service (``--site``, ``site=``).

The service serves its default ``paper`` site with no model, plus ``lab``
(added with ``POST /sites`` through the client, then surveyed and trained
through ``HttpClient(site="lab")``) and ``blind``.  Every answer that comes
back must be lab's: the default site has nothing to answer with.
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest

from client.errors import InvalidInputError, NotFoundError
from client.http import HttpClient
from client.zenoh_client import ZenohClient
from service import wire
from service.cli import main
from sim_robot.publisher import RobotLink
from tests.e2e.harness import ServiceThread, wait_for
from tests.site_docs import BLIND, LAB, add_sites, lab_centre_bearings, lab_survey

CELLS = (1, 42, 96)  # a corner, the middle, the far corner of the 8 x 12 grid


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceThread]:
    """A service whose ``lab`` site holds a trained model (20 labelled observations per cell); ``paper`` none."""
    with ServiceThread(tmp_path_factory.mktemp("client-sites") / "bearloc.db") as svc:
        add_sites(svc.url)
        with HttpClient(svc.url, site="lab") as http:
            http.observe(lab_survey(20))
            http.train()
        yield svc


def test_http_client_with_a_site_acts_on_that_sites_routes(lab: ServiceThread) -> None:
    with HttpClient(lab.url, site="lab") as http, HttpClient(lab.url) as default:
        world = http.world()
        assert world.name == "lab" and (world.rows, world.cols) == (8, 12) and len(world.cell_centres) == 96
        assert [lm.id for lm in world.landmarks] == [lm["id"] for lm in LAB["landmarks"]]
        models = http.models()
        assert models.active == 1 and models.models[0].n_observations == 96 * 20
        assert default.models().active is None  # trained in lab only
        for cell in CELLS:
            by_id = lab_centre_bearings(cell)
            est = http.localize(by_id)  # the object form, passed through as a mapping
            assert est.cell == cell and est.model_version == 1
            assert http.localize(list(by_id.values())).cell == cell  # the array form, the same answer
            partial = {k: v for k, v in by_id.items() if k != "tag-5"}  # tag-5 left out: unseen
            assert http.localize(partial, metric="naive_bayes").cell == cell
        batch = http.localize_batch(
            [wire.LocalizeQuery.model_validate({"bearings": lab_centre_bearings(c)}) for c in CELLS]
        )
        assert [e.cell for e in batch] == list(CELLS)
        robots = http.robots().robots
        assert [r.robot_id for r in robots] == ["lab-surveyor"] and default.robots().robots == []
        assert len(http.get_json("/observations?limit=5")["observations"]) == 5  # the site's own route


def test_http_client_sites_documents_and_refusals(lab: ServiceThread) -> None:
    with HttpClient(lab.url) as default, HttpClient(lab.url, site="lab") as http:
        listed = default.sites()
        assert listed.default == "paper" and {s.id for s in listed.sites} == {"paper", "lab", "blind"}
        assert http.site_info().model_dump() == LAB  # the client's own site
        assert default.site_info().id == "paper"  # the service's default
        assert default.site_info("blind").landmarks[0].x is None
        assert default.add_site(BLIND).id == "blind"  # the same document again: accepted as is
        with pytest.raises(InvalidInputError) as unknown_landmark:
            http.localize({"tag-1": 0.1, "tag-9": 0.2})
        assert (
            unknown_landmark.value.field == "bearings.tag-9" and "no landmark 'tag-9'" in unknown_landmark.value.reason
        )
    with HttpClient(lab.url, site="nope") as nope, pytest.raises(NotFoundError) as missing:
        nope.models()
    assert "unknown site 'nope'" in missing.value.reason
    with pytest.raises(InvalidInputError) as odd:
        HttpClient(lab.url, site="a/b")  # would change the route: refused before anything is sent
    assert odd.value.field == "site"


def test_zenoh_client_with_a_site_uses_that_sites_keys(lab: ServiceThread) -> None:
    with ZenohClient([lab.zenoh_endpoint], site="lab") as z, HttpClient(lab.url, site="lab") as http:
        assert z.keys == "bearloc/sites/lab"
        for cell in CELLS:
            over_zenoh = z.localize(lab_centre_bearings(cell))
            assert over_zenoh == http.localize(lab_centre_bearings(cell))  # bit for bit the REST answer
            assert over_zenoh.cell == cell
        assert [
            e.cell for e in z.localize_batch([wire.LocalizeQuery.model_validate({"bearings": lab_centre_bearings(1)})])
        ] == [1]
        assert z.models() == http.models()
        stream = z.subscribe_estimates("lab-pub")
        with RobotLink("lab-pub", [lab.zenoh_endpoint], site="lab") as robot:
            assert robot.wait_for_service(10)  # the service's token is the prefix's, whatever the site
            robot.publish(
                wire.Observation.model_validate({"robot_id": "lab-pub", "bearings": lab_centre_bearings(42), "t": 1.0})
            )
            est = wait_for(lambda: stream.get(timeout=0.2), "an estimate on bearloc/sites/lab/robot/lab-pub/estimate")
        assert est.cell == 42 and est.robot_id == "lab-pub" and est.t == 1.0
    with ZenohClient([lab.zenoh_endpoint]) as default:
        assert default.models().active is None
    with ZenohClient([lab.zenoh_endpoint], site="nope", timeout=5) as nope, pytest.raises(NotFoundError):
        nope.models()
    with pytest.raises(InvalidInputError):
        ZenohClient([lab.zenoh_endpoint], site="*")  # a wildcard would name every site


def test_cli_site_option_and_bearings_by_landmark_id(lab: ServiceThread, capsys: pytest.CaptureFixture[str]) -> None:
    words = [f"{k}={v:.4f}" for k, v in lab_centre_bearings(42).items()]
    assert main(["localize", *words, "--site", "lab", "--url", lab.url]) == 0
    assert capsys.readouterr().out.startswith("cell 42 ")
    assert main(["localize", *words[:4], "--site", "lab", "--zenoh", lab.zenoh_endpoint, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cell"] == 42  # tag-5 left out: unseen
    values = [w.split("=")[1] for w in words]
    assert main(["localize", *values[:2], "null", *values[3:], "--site", "lab", "--url", lab.url]) == 0
    assert capsys.readouterr().out.startswith("cell 42 ")
    assert main(["models", "--site", "lab", "--url", lab.url]) == 0
    assert capsys.readouterr().out.startswith("* v1 ")
    assert main(["models", "--site", "lab", "--zenoh", lab.zenoh_endpoint]) == 0
    assert capsys.readouterr().out.startswith("* v1 ")
    assert main(["models", "--url", lab.url]) == 0  # the default site: no model
    assert capsys.readouterr().out.startswith("no models yet")


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["localize", "tag-1=0.1", "0.2", "--site", "lab"], "give every bearing as ID=BEARING or none"),
        (["localize", "tag-1=0.1", "tag-1=0.2", "--site", "lab"], "landmark 'tag-1' is given twice"),
        (["localize", "tag-1=north", "--site", "lab"], "bearing of 'tag-1' ('north') is not a finite number"),
        (["localize", "tag-1=0.1", "tag-9=0.2", "--site", "lab"], "bearings.tag-9: site 'lab' has no landmark"),
        (["models", "--site", "nope"], "unknown site 'nope'"),
        (["models", "--site", "no spaces"], "site: site id must be"),
    ],
)
def test_cli_site_refusals_are_one_line_exit_1(
    lab: ServiceThread, capsys: pytest.CaptureFixture[str], argv: list[str], says: str
) -> None:
    assert main([*argv, "--url", lab.url]) == 1
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1, err
