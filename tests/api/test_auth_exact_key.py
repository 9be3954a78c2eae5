"""The bearer key is accepted only when it equals the configured key exactly (issue 19).

A key accepted when it was merely a prefix of the token (or the token a prefix
of it) was caught only by the slow reliability suite; these run against a real
server on loopback in a second or two.  The scheme is case-insensitive (RFC 9110
section 11.1); the key is not.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.api.servers import ThreadServer, settings_for, survey

KEY = "Exact-Key-0123456789"
OBS = survey(1)[0]
#: the one error shape of the API (docs/api.md): where, what, and a machine-readable type
REFUSED = {
    "detail": [{"loc": ["header", "authorization"], "msg": "missing or wrong bearer key", "type": "unauthorized"}]
}


@pytest.fixture(scope="module")
def keyed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    db: Path = tmp_path_factory.mktemp("auth") / "db.sqlite"
    with ThreadServer(settings_for(db, api_key=KEY)) as srv, httpx.Client(base_url=srv.base_url, timeout=30) as c:
        yield c


@pytest.mark.parametrize(
    "authorization",
    [
        f"Bearer {KEY}x",  # the key is a prefix of the token
        f"Bearer {KEY}{KEY}",
        f"Bearer {KEY} extra",
        f"Bearer {KEY[:-1]}",  # the token is a prefix of the key
        f"Bearer {KEY[:1]}",
        f"Bearer x{KEY}",  # the key is a suffix of the token
        f"Bearer {KEY[1:]}",
        f"Bearer {KEY.upper()}",  # the key is case-sensitive
        f"Bearer {KEY.lower()}",
        f"Bearer {KEY.swapcase()}",
        f"Bearer {KEY[:6]}{KEY[6].swapcase()}{KEY[7:]}",  # one letter in the other case
        "Bearer",  # not the "Bearer <key>" form
        f"Token {KEY}",
        f"Bearerx {KEY}",
        f"{KEY} Bearer",
    ],
)
def test_anything_but_the_exact_key_is_refused(keyed: httpx.Client, authorization: str) -> None:
    before = len(keyed.get("/observations").json()["observations"])
    r = keyed.post("/observations", json=OBS, headers={"Authorization": authorization})
    assert r.status_code == 401, (authorization, r.status_code, r.text)
    assert r.headers["www-authenticate"] == "Bearer"
    assert r.json() == REFUSED
    assert len(keyed.get("/observations").json()["observations"]) == before  # nothing was stored


def test_no_authorization_header_is_refused_in_the_same_words(keyed: httpx.Client) -> None:
    r = keyed.post("/models/train", json={})
    assert (r.status_code, r.headers["www-authenticate"], r.json()) == (401, "Bearer", REFUSED)


@pytest.mark.parametrize(
    "authorization", [f"Bearer {KEY}", f"bearer {KEY}", f"BEARER {KEY}", f"bEaReR {KEY}", f"Bearer   {KEY}"]
)
def test_the_exact_key_is_accepted_under_any_case_of_the_scheme(keyed: httpx.Client, authorization: str) -> None:
    """The scheme's case is free, and RFC 9110 allows one or more spaces before the credentials."""
    before = len(keyed.get("/observations").json()["observations"])
    r = keyed.post("/observations", json=OBS, headers={"Authorization": authorization})
    assert r.status_code == 202, (authorization, r.text)
    assert len(keyed.get("/observations").json()["observations"]) == before + 1
