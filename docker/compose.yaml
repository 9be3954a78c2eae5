# bearloc on a zenoh router:  docker compose -f docker/compose.yaml up --build
# Dashboard: http://localhost:8000/   API docs: http://localhost:8000/docs
# Host ports: BEARLOC_HTTP_PORT (REST, default 8000), BEARLOC_ZENOH_PORT (router, default 7447),
# published on BEARLOC_BIND (default 0.0.0.0, every interface; 127.0.0.1 for this machine only).
#
# Two sites: the paper's room (`paper`, the default site, always served) and
# the lab (`lab`, 6 x 4 m, 8 x 12 cells), its document mounted from
# docker/sites/lab.json (the same document as service/core/sites/lab.json) and
# listed in BEARLOC_SITES. Each site has a survey and a localizing robot; the
# trainer trains every site the service lists (GET /sites). The lab's data
# lives in /data/bearloc.sites/lab.db, on the same volume.
#
# Every zenoh session here is a *client* of the router (mode client, one
# explicit tcp endpoint, no multicast scouting), so all traffic goes through
# the router and nothing depends on container-to-container peer links.

# Every service of the bearloc image: `service` builds it, the others run it
# with `pull_policy: never` (the image is local; Compose v2 would otherwise try
# to pull bearloc:latest from a registry). The image has no HEALTHCHECK: only
# `service` has one, below.
x-bearloc: &bearloc
  image: bearloc:latest
  restart: unless-stopped

x-bearloc-run: &bearloc-run
  <<: *bearloc
  pull_policy: never

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${BEARLOC_BIND:-0.0.0.0}:${BEARLOC_ZENOH_PORT:-7447}:7447"

  service:
    <<: *bearloc
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["bearloc", "serve"]
    environment:
      BEARLOC_STORE__PATH: /data/bearloc.db
      BEARLOC_API__HOST: 0.0.0.0
      BEARLOC_API__PORT: "8000"
      BEARLOC_ZENOH__MODE: client
      BEARLOC_ZENOH__LISTEN: "[]"
      BEARLOC_ZENOH__CONNECT: '["tcp/router:7447"]'
      BEARLOC_SITES: '["/etc/bearloc/sites/lab.json"]'
    volumes:
      - bearloc-data:/data
      - ./sites:/etc/bearloc/sites:ro
    ports:
      - "${BEARLOC_BIND:-0.0.0.0}:${BEARLOC_HTTP_PORT:-8000}:8000"
    # Liveness of the REST front (/healthz); the trainer waits for it (service_healthy).
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]
      interval: 5s
      timeout: 3s
      start_period: 90s
      retries: 3
    depends_on:
      - router

  # Trains the first model of each site once its robots have sent enough data,
  # then prints a status line every few seconds (the same loop as `make demo`).
  trainer:
    <<: *bearloc-run
    command: ["python", "-m", "service.demo", "--attach", "http://service:8000", "--train-at", "100"]
    depends_on:
      service:
        condition: service_healthy

  robot-survey:
    <<: *bearloc-run
    command:
      ["bearloc", "robot", "--id", "r1", "--survey", "--rate", "10", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      - router
      - service

  robot-localize:
    <<: *bearloc-run
    command: ["bearloc", "robot", "--id", "r2", "--rate", "10", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      - router
      - service

  # The lab's robots take the site's document from the service (GET /sites/lab),
  # so they wait until it answers; they use the site's keys bearloc/sites/lab/...
  robot-lab-survey:
    <<: *bearloc-run
    command:
      ["bearloc", "robot", "--id", "r3", "--site", "lab", "--url", "http://service:8000", "--survey", "--rate", "10", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      router:
        condition: service_started
      service:
        condition: service_healthy

  robot-lab-localize:
    <<: *bearloc-run
    command:
      ["bearloc", "robot", "--id", "r4", "--site", "lab", "--url", "http://service:8000", "--rate", "5", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      router:
        condition: service_started
      service:
        condition: service_healthy

volumes:
  bearloc-data:
