# Override for tests/e2e/test_compose_docker.py: replaces ONLY the router.
#
# The eclipse/zenoh image cannot be pulled where the test runs, so the router
# is the project image running one zenoh session in router mode, opened from
# the very config the real router gets (docker/zenoh-router.json5, mounted by
# docker/compose.yaml at /etc/zenoh/router.json5: mode router, listen
# tcp/0.0.0.0:7447, multicast scouting off). Ports, volume, restart policy and
# every other service stay as docker/compose.yaml has them.
#
#   docker-compose -f docker/compose.yaml -f tests/e2e/compose.router-standin.yaml up -d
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
