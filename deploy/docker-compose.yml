# AGV Nav across containers: a zenoh router and one container per service, all zenoh clients of
# the router (deploy/zenoh/client.json5). From the repository root:
#   docker compose -f deploy/docker-compose.yml up --build            # router, sim, planner, controller
#   docker compose -f deploy/docker-compose.yml --profile record up   # + the MCAP recorder
#   docker compose -f deploy/docker-compose.yml --profile train up    # + trainer and actors
# Send a goal from the host:  agv goal 2.5 2.5 --wait --mode client --connect tcp/127.0.0.1:7447
# This file is the one place where 0.0.0.0 and container addresses appear (see README.md here).
# Needs Compose v2 (`docker compose`): the top-level `name:` is not known to docker-compose 1.x.
name: agvnav

x-service: &service
  image: agvnav:latest
  restart: unless-stopped
  stop_grace_period: 10s            # SIGTERM first: nodes close their sessions, the recorder its file
  networks: [agv]
  volumes:
    - ./zenoh:/etc/agv/zenoh:ro
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    image: agvnav:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    restart: unless-stopped
    networks: [agv]
    volumes:
      - ./zenoh:/etc/agv/zenoh:ro
    # router-acl.json5 / router-auth.json5 / router-tls.json5 for access control, passwords, TLS
    command: ["router", "--zenoh-config", "/etc/agv/zenoh/router.json5"]
    ports:
      - "127.0.0.1:7447:7447"      # reachable from this host only; open it to the LAN on purpose
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 2s
      timeout: 2s
      retries: 15

  sim:
    <<: *service
    command: ["sim", "--world", "arena_dynamic", "--clock", "realtime",
              "--zenoh-config", "/etc/agv/zenoh/client.json5"]

  planner:
    <<: *service
    command: ["planner", "--algo", "sac", "--zenoh-config", "/etc/agv/zenoh/client.json5"]

  controller:
    <<: *service
    command: ["controller", "--algo", "oddpg", "--zenoh-config", "/etc/agv/zenoh/client.json5"]

  recorder:
    <<: *service
    profiles: [record]
    volumes:
      - ./zenoh:/etc/agv/zenoh:ro
      - recordings:/data
    command: ["record", "--keys", "agv/**", "--zenoh-config", "/etc/agv/zenoh/client.json5"]

  trainer:
    <<: *service
    profiles: [train]
    volumes:
      - ./zenoh:/etc/agv/zenoh:ro
      - runs:/data
    # --resume on every start: the first one finds no checkpoint and starts fresh (it logs so)
    command: ["trainer", "--algo", "oddpg", "--out", "/data/trainer-oddpg", "--resume",
              "--zenoh-config", "/etc/agv/zenoh/client.json5"]

  actors:
    <<: *service
    profiles: [train]
    deploy:
      replicas: 2                   # each container runs --n actor processes
    command: ["actor", "--algo", "oddpg", "--n", "2", "--world", "open8x8",
              "--zenoh-config", "/etc/agv/zenoh/client.json5"]

networks:
  agv: {}

volumes:
  recordings: {}
  runs: {}
