"""ZenohNode life cycle: start/close idempotent, threads joined, context manager, no restart after close."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
import zenoh

from service import wire

from .conftest import Service, ask, connect, free_port, make_settings, ok_json, session_config, survey, wait_for


def _node_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("zenoh-")]


def test_start_and_close_are_idempotent_and_join_every_worker(tmp_path: Path) -> None:
    svc = Service(make_settings(tmp_path / "bearloc.db", free_port(), workers=2))
    try:
        assert svc.node.start() is svc.node.start()
        names = _node_threads()
        assert sorted(names) == sorted(
            ["zenoh-ingest-0", "zenoh-ingest-1", "zenoh-liveliness"]
            + [f"zenoh-query-{k}{s}" for k in ("localize", "distance", "models") for s in ("", "-sites")]
        )
        svc.node.close()
        svc.node.close()
        assert _node_threads() == []
        with pytest.raises(RuntimeError, match="closed"):
            svc.node.start()
    finally:
        svc.close()


def test_context_manager_serves_then_leaves_the_network(tmp_path: Path) -> None:
    svc = Service(make_settings(tmp_path / "bearloc.db", free_port()))
    try:
        with svc.node, connect(svc.port) as session:
            assert ok_json(ask(session, wire.models_key())) == {"models": [], "active": None}
        assert _node_threads() == []
        with zenoh.open(session_config(svc.port)) as lonely:  # a peer opens anyway; nothing answers now
            assert list(lonely.get(wire.models_key(), timeout=0.5)) == []
    finally:
        svc.close()


def test_two_ingest_workers_store_everything(tmp_path: Path) -> None:
    svc = Service(make_settings(tmp_path / "bearloc.db", free_port(), workers=2, ingest_batch=8))
    try:
        svc.node.start()
        sent = survey(4, seed=9, robot_id="r9")
        with connect(svc.port) as session:
            pub = session.declare_publisher(
                wire.observation_key("r9"),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for obs in sent:
                pub.put(obs.model_dump_json())
            wait_for(lambda: svc.store.count_observations() == len(sent), f"{len(sent)} observations stored")
    finally:
        svc.close()
