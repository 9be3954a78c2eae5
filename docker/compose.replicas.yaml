# bearloc scaled out: two replicas over one PostgreSQL database, behind one zenoh router.
#   docker compose -f docker/compose.replicas.yaml up --build
# Dashboard of every site from either replica: http://localhost:8000/ (replica a), http://localhost:8001/ (b).
# Host ports: BEARLOC_HTTP_PORT (replica a, default 8000), BEARLOC_HTTP_PORT_B (replica b, default 8001),
# BEARLOC_ZENOH_PORT (router, default 7447), on BEARLOC_BIND (default 0.0.0.0; 127.0.0.1 for this machine only).
# docs/cluster.md says how replicas share the sites; docker/compose.yaml is the one-process deployment.
#
# The same two sites as docker/compose.yaml: the paper's room (`paper`, the default site) and the lab, its
# document mounted from docker/sites/. Each site is live on exactly one replica at a time (a lease in the
# database, announced by a zenoh liveliness token); either replica answers every site over REST (a site
# owned by the other is forwarded to it over zenoh) and its dashboard streams every site. Robots publish on
# the site's keys and zenoh routes each to the owner; stop one replica and the other takes its sites over
# within seconds. Every zenoh session is a client of the router (no multicast scouting).
#
# The database password below is the demo's; set BEARLOC_DB_PASSWORD for anything else.

x-bearloc: &bearloc
  image: bearloc:latest
  restart: unless-stopped

x-bearloc-run: &bearloc-run
  <<: *bearloc
  pull_policy: never

x-replica-env: &replica-env
  BEARLOC_STORE__URL: postgresql://bearloc:${BEARLOC_DB_PASSWORD:-bearloc}@postgres:5432/bearloc
  BEARLOC_API__HOST: 0.0.0.0
  BEARLOC_API__PORT: "8000"
  BEARLOC_ZENOH__MODE: client
  BEARLOC_ZENOH__LISTEN: "[]"
  BEARLOC_ZENOH__CONNECT: '["tcp/router:7447"]'
  BEARLOC_SITES: '["/etc/bearloc/sites/lab.json"]'

x-replica: &replica
  command: ["bearloc", "serve"]
  volumes:
    - ./sites:/etc/bearloc/sites:ro
  # Liveness of the REST front (/healthz); the trainer and the lab's robots wait for it (service_healthy).
  healthcheck:
    test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]
    interval: 5s
    timeout: 3s
    start_period: 90s
    retries: 3
  depends_on:
    router:
      condition: service_started
    postgres:
      condition: service_healthy

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${BEARLOC_BIND:-0.0.0.0}:${BEARLOC_ZENOH_PORT:-7447}:7447"

  postgres:
    image: postgres:15-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: bearloc
      POSTGRES_PASSWORD: ${BEARLOC_DB_PASSWORD:-bearloc}
      POSTGRES_DB: bearloc
    volumes:
      - bearloc-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-h", "127.0.0.1", "-U", "bearloc", "-d", "bearloc"]
      interval: 2s
      timeout: 3s
      retries: 30

  replica-a:
    <<: [*bearloc, *replica]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      <<: *replica-env
      BEARLOC_CLUSTER__REPLICA_ID: a
    ports:
      - "${BEARLOC_BIND:-0.0.0.0}:${BEARLOC_HTTP_PORT:-8000}:8000"

  replica-b:
    <<: [*bearloc-run, *replica]
    environment:
      <<: *replica-env
      BEARLOC_CLUSTER__REPLICA_ID: b
    ports:
      - "${BEARLOC_BIND:-0.0.0.0}:${BEARLOC_HTTP_PORT_B:-8001}:8000"

  # Trains the first model of each site once its robots have sent enough data, through replica a (a site it
  # does not own is forwarded to its owner), then prints a status line every few seconds.
  trainer:
    <<: *bearloc-run
    command: ["python", "-m", "service.demo", "--attach", "http://replica-a:8000", "--train-at", "100"]
    depends_on:
      replica-a:
        condition: service_healthy

  robot-survey:
    <<: *bearloc-run
    command:
      ["bearloc", "robot", "--id", "r1", "--survey", "--rate", "10", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      - router
      - replica-a

  robot-localize:
    <<: *bearloc-run
    command: ["bearloc", "robot", "--id", "r2", "--rate", "10", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      - router
      - replica-a

  # The lab's robots take the site's document from replica b (any replica serves GET /sites/lab).
  robot-lab-survey:
    <<: *bearloc-run
    command:
      ["bearloc", "robot", "--id", "r3", "--site", "lab", "--url", "http://replica-b:8000", "--survey", "--rate", "10", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      router:
        condition: service_started
      replica-b:
        condition: service_healthy

  robot-lab-localize:
    <<: *bearloc-run
    command:
      ["bearloc", "robot", "--id", "r4", "--site", "lab", "--url", "http://replica-b:8000", "--rate", "5", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      router:
        condition: service_started
      replica-b:
        condition: service_healthy

volumes:
  bearloc-pg:
