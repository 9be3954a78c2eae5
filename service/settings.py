"""One settings object for the whole service (pydantic-settings, prefix ``BEARLOC_``).

Values come, highest priority first, from: keyword arguments (tests), the
environment (``BEARLOC_API_KEY``, nested groups with ``__``, e.g.
``BEARLOC_STORE__PATH=/var/lib/bearloc.db``), an optional config file named by
``BEARLOC_CONFIG`` (``.json`` or ``.toml``, same nesting as the groups below),
and the defaults written here.  Every field carries a description; the README's
"Settings" section lists them all with their defaults.

This module imports neither zenoh nor fastapi: the zenoh node turns
:class:`ZenohSettings` into a ``zenoh.Config`` itself.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    JsonConfigSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

CONFIG_ENV = "BEARLOC_CONFIG"


#: log levels both ``logging`` and uvicorn know
LogLevel = Literal["critical", "error", "warning", "info", "debug"]


class _Group(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # every number finite: NaN or inf is refused


class StoreSettings(_Group):
    """Where and how observations and model versions are kept."""

    path: Path = Field(
        default=Path("./data/bearloc.db"),
        description="SQLite database file; its folder is created on start. WAL journal mode.",
    )
    synchronous: Literal["FULL", "NORMAL"] = Field(
        default="FULL",
        description=(
            "SQLite `PRAGMA synchronous`. With WAL, NORMAL already keeps every committed (acknowledged) "
            "transaction through a process kill (kill -9) because the commit is in the OS page cache; FULL also "
            "fsyncs the WAL on each commit, so acknowledged data survives power loss and OS crashes too."
        ),
    )
    busy_timeout_ms: int = Field(default=5000, ge=0, description="how long a writer waits for the SQLite lock, ms")
    url: SecretStr | None = Field(
        default=None,
        description=(
            "PostgreSQL instead of SQLite: a libpq URL (`postgresql://user:password@host:5432/dbname`); `store.path` "
            "is then unused. The main store is the schema `bearloc`, every other site the schema `site_<id>`; "
            "`synchronous` sets `synchronous_commit` (FULL: on, NORMAL: off), `busy_timeout_ms` `lock_timeout`; "
            "never logged (it may hold a password)"
        ),
    )

    @field_validator("url")
    @classmethod
    def _postgresql_url(cls, value: SecretStr | None) -> SecretStr | None:
        """Only PostgreSQL URLs: SQLite is chosen by leaving ``url`` unset (then ``path`` is the file)."""
        if value is not None and not value.get_secret_value().startswith(("postgresql://", "postgres://")):
            raise ValueError("store.url must be a postgresql:// URL (leave it unset for SQLite at store.path)")
        return value


class ApiSettings(_Group):
    """The REST front door."""

    host: str = Field(default="127.0.0.1", description="address uvicorn binds")
    port: int = Field(default=8000, ge=0, le=65535, description="TCP port uvicorn binds (0 = any free port)")
    max_body_bytes: int = Field(
        default=1 << 20, ge=1024, description="request bodies larger than this are refused with 413"
    )
    inline_localize_max: int = Field(
        default=64,
        ge=0,
        description="localize batches up to this size run on the event loop; larger ones go to the thread pool",
    )


class ModelSettings(_Group):
    """The per-cell classifier, its training and its online updates."""

    snapshot_every_n: int = Field(
        default=200, ge=1, description="publish a new snapshot after this many labelled observations"
    )
    snapshot_every_s: float = Field(
        default=2.0, gt=0, description="... or this many seconds after the first unpublished labelled observation"
    )
    online_updates: bool = Field(
        default=True, description="fold labelled observations into the active model's statistics as they arrive"
    )
    unknown_level: float = Field(
        default=1e-3, gt=0, lt=1, description="significance level of the unknown-place test (chi-square)"
    )
    reg: float = Field(default=1e-12, ge=0, description="ridge added to variance/covariance diagonals, rad^2")
    min_samples: int = Field(
        default=10, ge=2, description="observations (per landmark pair) a cell needs before it is ever predicted"
    )
    priors: Literal["uniform", "counts"] = Field(
        default="uniform", description="cell prior: uniform over usable cells, or proportional to their counts"
    )
    holdout_fraction: float = Field(
        default=0.2, ge=0, lt=1, description="share of labelled observations held out to measure accuracy"
    )
    holdout_seed: int = Field(
        default=0,
        description=(
            "seed of the held-out split: a row is held out when a seeded hash of its row id falls below "
            "holdout_fraction (reproducible reports, whatever the chunking)"
        ),
    )
    read_chunk_rows: int = Field(
        default=20_000,
        ge=1,
        le=1_000_000_000,  # SQLite takes it as a 64-bit LIMIT; 1e9 already means "everything at once"
        description=(
            "labelled rows read from the store at a time when training, evaluating and replaying "
            "(bounds memory whatever is stored)"
        ),
    )
    default_metric: Literal["euclidean", "naive_bayes", "mahalanobis"] = Field(
        default="naive_bayes", description="the measure `auto` uses when no held-out accuracy exists"
    )
    geometric_max_observations: int = Field(
        default=20_000,
        ge=1,
        description=(
            "newest labelled observations with a position (robot-frame ones also with a heading) the geometric "
            "measure learns the landmarks from"
        ),
    )


class GraphSettings(_Group):
    """The geodesic graph built from unlabelled observations (optional model part)."""

    enabled: bool = Field(default=True, description="build a graph when training and enough observations exist")
    min_observations: int = Field(
        default=200, ge=2, description="observations (every landmark seen) needed before a graph is built"
    )
    max_observations: int = Field(
        default=2000,
        ge=2,
        description="newest observations used as graph vertices (bounds training time and the n^2 distance table)",
    )
    rebuild_every: int | None = Field(
        default=2000,
        ge=1,
        description=(
            "retrain (cells + graph + SOM) in the background and activate the result once this many observations "
            "have been stored after the newest version's training data (so an activated older version or a "
            "rollback stays until then; with no model yet: after the first this many); null = train only on "
            "POST /models/train"
        ),
    )
    method: Literal["walk", "knn", "paper"] = Field(
        default="walk", description="graph method of `service.core.graph.build_graph`: walk|knn|paper"
    )
    step: float | None = Field(default=None, gt=0, description="robot step between observations, metres (if known)")
    som: bool = Field(
        default=True,
        description="also fit a geodesic SOM on the graph (unsupervised cells: localize works with no labels at all)",
    )
    som_rows: int | None = Field(default=None, ge=1, description="SOM neuron rows; null = the world's cell rows")
    som_cols: int | None = Field(default=None, ge=1, description="SOM neuron columns; null = the world's cell columns")
    som_epochs: int = Field(default=30, ge=1, description="batch epochs of the SOM")

    som_seed: int = Field(default=0, ge=0, description="seed of the SOM's random generator (training is reproducible)")

    @field_validator("rebuild_every", "step", "som_rows", "som_cols", mode="before")
    @classmethod
    def _null_word(cls, value: object) -> object:
        """``null`` / ``none`` (any case) from an environment variable mean null, as JSON's ``null`` does (TOML
        has no null: an environment variable or a JSON file is how these are switched off)."""
        return None if isinstance(value, str) and value.strip().lower() in ("null", "none") else value

    @model_validator(mode="after")
    def _graph_can_be_built(self) -> GraphSettings:
        if self.min_observations > self.max_observations:
            raise ValueError(
                f"min_observations ({self.min_observations}) exceeds max_observations ({self.max_observations}): "
                "no graph could ever be built"
            )
        return self


class ZenohSettings(_Group):
    """The zenoh front door (the zenoh node builds its `zenoh.Config` from these)."""

    enabled: bool = Field(default=True, description="start the zenoh node with the service")
    mode: Literal["peer", "client", "router"] = Field(default="peer", description="zenoh session mode")
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"], description="endpoints to listen on")
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to")
    multicast_scouting: bool = Field(default=False, description="multicast scouting (off: explicit endpoints only)")
    prefix: str = Field(default="bearloc", description="first chunk of every key expression")
    username: str | None = Field(default=None, description="zenoh user/password authentication: user")
    password: SecretStr | None = Field(default=None, description="zenoh user/password authentication: password")
    queue_size: int = Field(default=10_000, ge=1, description="capacity of the channels between callbacks and workers")
    workers: int = Field(default=1, ge=1, le=64, description="worker threads draining the channels")
    auth_dictionary_file: Path | None = Field(
        default=None,
        description="file of `user:password` lines; when set, sessions connecting to this node must match one",
    )
    ingest_batch: int = Field(
        default=512, ge=1, description="most observations a zenoh worker stores in one transaction"
    )
    query_poll_us: int = Field(
        default=0,
        ge=0,
        le=100_000,
        description="how long a query worker polls its channel before it blocks, microseconds (0: block at once)",
    )

    @model_validator(mode="after")
    def _credentials_together(self) -> ZenohSettings:
        if (self.username is None) != (self.password is None):
            raise ValueError("username and password go together: give both or neither")
        return self

    def to_zenoh_config_json5(self) -> str:
        """The zenoh configuration these settings describe, as JSON5 text for ``zenoh.Config.from_json5``."""
        cfg: dict[str, Any] = {
            "mode": self.mode,
            "listen": {"endpoints": list(self.listen)},
            "connect": {"endpoints": list(self.connect)},
            "scouting": {"multicast": {"enabled": self.multicast_scouting}},
        }
        if self.username is not None and self.password is not None:
            cfg["transport"] = {
                "auth": {"usrpwd": {"user": self.username, "password": self.password.get_secret_value()}}
            }
        return json.dumps(cfg)


class ClusterSettings(_Group):
    """Replica mode: several services on one PostgreSQL database, each site live on one of them (docs/cluster.md)."""

    replica_id: str | None = Field(
        default=None,
        pattern=r"^[A-Za-z0-9_.\-]{1,32}$",
        description="this replica's id; set: replica mode (needs store.url), unset: one process serves every site",
    )
    lease_s: float = Field(default=3.0, gt=0, le=600, description="how long a site's lease lasts without a renewal, s")
    renew_s: float = Field(default=1.0, gt=0, description="how often a replica renews and claims leases, s")

    @model_validator(mode="after")
    def _renew_within_lease(self) -> ClusterSettings:
        if self.renew_s >= self.lease_s:
            raise ValueError(f"renew_s ({self.renew_s}) must be less than lease_s ({self.lease_s})")
        return self


class Settings(BaseSettings):
    """Everything the service can be told; see the README "Settings" section."""

    model_config = SettingsConfigDict(env_prefix="BEARLOC_", env_nested_delimiter="__", extra="forbid")

    api_key: SecretStr | None = Field(
        default=None,
        description="when set, mutating routes need `Authorization: Bearer <key>` (reads stay open); never logged",
    )
    default_site: str = Field(
        default="paper",
        pattern=r"^[A-Za-z0-9_.\-]{1,64}$",
        description="the site of the routes and zenoh keys without a site in them",
    )
    sites: list[str | dict[str, Any]] = Field(
        default_factory=list,
        description=(
            "sites to serve besides those stored: site-document files (.json / .toml) or documents; "
            "the shipped site `paper` is always there"
        ),
    )
    store: StoreSettings = Field(default_factory=StoreSettings, description="SQLite (default) or PostgreSQL store")
    api: ApiSettings = Field(default_factory=ApiSettings, description="REST front door")
    model: ModelSettings = Field(default_factory=ModelSettings, description="classifier, training, online updates")
    graph: GraphSettings = Field(default_factory=GraphSettings, description="geodesic graph")
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings, description="zenoh front door")
    cluster: ClusterSettings = Field(default_factory=ClusterSettings, description="replicas on one database")
    log_level: LogLevel = Field(
        default="info", description="log level of the service and uvicorn: critical|error|warning|info|debug"
    )

    @field_validator("api_key")
    @classmethod
    def _key_not_empty(cls, value: SecretStr | None) -> SecretStr | None:
        """An empty key (an unset variable substituted into a compose file) would let anyone in with an empty token."""
        if value is not None and not value.get_secret_value().strip():
            raise ValueError("the API key is empty: give a key, or leave BEARLOC_API_KEY unset for open routes")
        return value

    @model_validator(mode="after")
    def _replicas_share_a_database(self) -> Settings:
        if self.cluster.replica_id is not None:
            if self.store.url is None:
                raise ValueError("cluster.replica_id needs store.url: replicas share one PostgreSQL database")
            if not self.zenoh.enabled:
                raise ValueError("cluster.replica_id needs zenoh: replicas forward and announce over it")
        return self

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_log_level(cls, value: object) -> object:
        """``INFO`` and ``info`` alike (the environment is often upper case)."""
        return value.lower() if isinstance(value, str) else value

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Keyword arguments > environment > the ``BEARLOC_CONFIG`` file > defaults."""
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        config = os.environ.get(CONFIG_ENV)
        if config:
            path = Path(config)
            if not path.is_file():
                raise FileNotFoundError(f"{CONFIG_ENV}={config!r} is not a file")
            if path.suffix.lower() == ".toml":
                sources.append(TomlConfigSettingsSource(settings_cls, toml_file=path))
            else:
                text = path.read_text()
                if text.strip() and not isinstance(json.loads(text), dict):
                    raise ValueError(f"{CONFIG_ENV}={config!r} must hold a JSON object (the settings groups)")
                sources.append(JsonConfigSettingsSource(settings_cls, json_file=path))
        return tuple(sources)


#: ``BEARLOC_*`` variables other bearloc tools read (the client CLI, the simulated robot): not the service's
OTHER_TOOLS_ENV = frozenset({"BEARLOC_URL", "BEARLOC_ROBOT_ZENOH_PASSWORD", CONFIG_ENV})


def unknown_environment(environ: Mapping[str, str]) -> list[str]:
    """The ``BEARLOC_*`` variables in ``environ`` that name no setting (a typo such as ``BEARLOC_API_KEYS``).

    A nested name with an unknown field (``BEARLOC_MODEL__FOO``) is refused by the
    settings themselves; an unknown top-level one is ignored by pydantic-settings,
    so the service warns about it.
    """
    fields = set(Settings.model_fields)
    out = []
    for name in sorted(environ):
        if not name.startswith("BEARLOC_") or name in OTHER_TOOLS_ENV:
            continue
        if name.removeprefix("BEARLOC_").split("__", 1)[0].lower() not in fields:
            out.append(name)
    return out
