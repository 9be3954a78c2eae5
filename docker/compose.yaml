# bearloc on a zenoh router:  docker compose -f docker/compose.yaml up --build
# Dashboard: http://localhost:8000/   API docs: http://localhost:8000/docs
#
# Every zenoh session here is a *client* of the router (mode client, one
# explicit tcp endpoint, no multicast scouting), so all traffic goes through
# the router and nothing depends on container-to-container peer links.

x-bearloc: &bearloc
  image: bearloc:latest
  restart: unless-stopped

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"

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
    volumes:
      - bearloc-data:/data
    ports:
      - "8000:8000"
    depends_on:
      - router

  # Trains the first model once the survey robot has sent enough data, then
  # prints a status line every few seconds (the same loop as `make demo`).
  trainer:
    <<: *bearloc
    command: ["python", "-m", "service.demo", "--attach", "http://service:8000", "--train-at", "100"]
    depends_on:
      service:
        condition: service_healthy

  robot-survey:
    <<: *bearloc
    command:
      ["bearloc", "robot", "--id", "r1", "--survey", "--rate", "10", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      - router
      - service

  robot-localize:
    <<: *bearloc
    command: ["bearloc", "robot", "--id", "r2", "--rate", "10", "--mode", "client", "--connect", "tcp/router:7447", "--wait-service", "60"]
    depends_on:
      - router
      - service

volumes:
  bearloc-data:
