# Override for tests/e2e/test_compose_replicas_docker.py: replaces ONLY the router and PostgreSQL.
#
# Neither eclipse/zenoh nor postgres can be pulled where the test runs. The router is the project image
# running one zenoh session in router mode from docker/zenoh-router.json5 (as compose.router-standin.yaml);
# PostgreSQL is Debian's postgresql-15 on a debootstrap'd rootfs (tests/e2e/docker_engine.py, PG_IMAGE)
# running tests/e2e/postgres-standin.sh, which does what the postgres image does with POSTGRES_USER,
# POSTGRES_PASSWORD and POSTGRES_DB. Environment, volume, health check and every other service stay as
# docker/compose.replicas.yaml has them.
#
#   docker-compose -f docker/compose.replicas.yaml -f tests/e2e/compose.replicas-standin.yaml up -d
services:
  router:
    image: bearloc:latest
    pull_policy: never
    command:
      - python
      - -c
      - |
        import signal, sys, zenoh
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
        cfg = zenoh.Config.from_file("/etc/zenoh/router.json5")
        assert cfg.get_json("mode") == '"router"' and cfg.get_json("scouting/multicast/enabled") == "false"
        session = zenoh.open(cfg)
        print("zenoh router stand-in up:", cfg.get_json("listen/endpoints"), flush=True)
        while True:
            signal.pause()

  postgres:
    image: bearloc-postgres:bookworm
    pull_policy: never
    command: ["sh", "/standin/postgres-standin.sh"]
    volumes:
      - ../tests/e2e/postgres-standin.sh:/standin/postgres-standin.sh:ro
