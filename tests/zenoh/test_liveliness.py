"""Liveliness: robots' tokens drive engine.robots(); the service declares its own token while it runs."""

from __future__ import annotations

import zenoh

from service import wire

from .conftest import Service, connect, recv, session_config, wait_for


def _alive(svc: Service, robot_id: str) -> bool | None:
    for r in svc.engine.robots().robots:
        if r.robot_id == robot_id:
            return r.alive
    return None


def test_a_robot_token_shows_alive_until_its_session_closes(service: Service) -> None:
    robot = connect(service.port)
    token = robot.liveliness().declare_token(wire.robot_liveliness_key("rover-7"))  # kept: dropping undeclares
    wait_for(lambda: _alive(service, "rover-7") is True, "rover-7 alive")
    robot.close()
    del token
    wait_for(lambda: _alive(service, "rover-7") is False, "rover-7 not alive after its session closed")


def test_undeclaring_the_token_marks_the_robot_gone(service: Service) -> None:
    with connect(service.port) as robot:
        token = robot.liveliness().declare_token(wire.robot_liveliness_key("rover-8"))
        wait_for(lambda: _alive(service, "rover-8") is True, "rover-8 alive")
        token.undeclare()
        wait_for(lambda: _alive(service, "rover-8") is False, "rover-8 gone after undeclare")


def test_tokens_that_are_not_robot_ids_are_ignored(service: Service) -> None:
    with connect(service.port) as robot:
        tokens = [
            robot.liveliness().declare_token("bearloc/robot/bad@id/alive"),
            robot.liveliness().declare_token(wire.robot_liveliness_key("ok-1")),
        ]
        wait_for(lambda: _alive(service, "ok-1") is True, "ok-1 alive")
        del tokens
    assert [r.robot_id for r in service.engine.robots().robots] == ["ok-1"]


def test_the_service_token_lives_as_long_as_the_node(service: Service) -> None:
    with zenoh.open(session_config(service.port)) as watcher:
        tokens = watcher.liveliness().declare_subscriber(
            wire.service_liveliness_key(), zenoh.handlers.FifoChannel(16), history=True
        )
        assert recv(tokens.handler, "service token").kind == zenoh.SampleKind.PUT
        service.node.close()
        assert recv(tokens.handler, "service token withdrawn").kind == zenoh.SampleKind.DELETE
