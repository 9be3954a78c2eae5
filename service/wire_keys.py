"""The zenoh key expressions of the one wire schema: each site's keys, and the default site's without ``sites/``.

``P`` is the prefix (``zenoh.prefix``, default ``bearloc``); one site's keys take
``site_prefix(site, P)`` as their prefix: ``bearloc/sites/lab/robot/r1/observation``.
"""

from __future__ import annotations

DEFAULT_PREFIX = "bearloc"


def observation_key(robot_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Where robot ``robot_id`` publishes its observations."""
    return f"{prefix}/robot/{robot_id}/observation"


def estimate_key(robot_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Where the service publishes estimates for robot ``robot_id``."""
    return f"{prefix}/robot/{robot_id}/estimate"


def robot_liveliness_key(robot_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The liveliness token a robot declares while it runs."""
    return f"{prefix}/robot/{robot_id}/alive"


def observation_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    """Key expression matching every robot's observations."""
    return f"{prefix}/robot/*/observation"


def robot_liveliness_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    """Key expression matching every robot's liveliness token."""
    return f"{prefix}/robot/*/alive"


def localize_key(prefix: str = DEFAULT_PREFIX) -> str:
    """Queryable answering :class:`LocalizeQuery` / :class:`LocalizeBatch`."""
    return f"{prefix}/localize"


def distance_key(prefix: str = DEFAULT_PREFIX) -> str:
    """Queryable answering :class:`DistanceQuery`."""
    return f"{prefix}/distance"


def models_key(prefix: str = DEFAULT_PREFIX) -> str:
    """Queryable answering with a :class:`ModelList`."""
    return f"{prefix}/models"


def service_liveliness_key(prefix: str = DEFAULT_PREFIX) -> str:
    """The liveliness token the service declares while it runs."""
    return f"{prefix}/service/alive"


def robot_id_from_key(key: str) -> str | None:
    """The robot id in ``{prefix}/robot/{id}/...``, or ``None`` when the key has another shape."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[-3] == "robot":
        return parts[-2]
    return None


def site_prefix(site: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The prefix of one site's keys: ``{prefix}/sites/{site}`` (the key functions above take it as ``prefix``)."""
    return f"{prefix}/sites/{site}"


def site_from_key(key: str, prefix: str = DEFAULT_PREFIX) -> str | None:
    """The site of a key under ``{prefix}/sites/{site}/...``; ``None`` for a key of the default site (no
    ``sites/`` part)."""
    rest = key[len(prefix) + 1 :] if key.startswith(prefix + "/") else ""
    if rest.startswith("sites/"):
        return rest.split("/", 2)[1]
    return None


# replica mode (docs/cluster.md)


def rest_key(site: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The queryable an owner declares for REST requests forwarded to one of its sites."""
    return f"{site_prefix(site, prefix)}/rest"


def owner_key(site: str, owner: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The liveliness token of a site's owner (``owner``: its ``cluster.replica_id``)."""
    return f"{site_prefix(site, prefix)}/owner/{owner}"


def owner_wildcard(prefix: str = DEFAULT_PREFIX) -> str:
    """Key expression matching every site's owner tokens."""
    return owner_key("*", "*", prefix)


def replica_key(replica: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The liveliness token a replica declares while it runs."""
    return f"{prefix}/cluster/replicas/{replica}"
