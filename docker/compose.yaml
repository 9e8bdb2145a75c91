# MapDream, deployed: a Zenoh router, the inference server, the RFT trainer sidecar that
# pushes each new checkpoint to the server, and a simulated robot (docs/deployment.md).
# From the repository root:
#   export MAPDREAM_ADMIN_TOKEN=$(openssl rand -hex 16)   # the admin routes' bearer token
#   docker compose -f docker/compose.yaml up --build
# The server answers on 127.0.0.1:8000 (HTTP) and, through the router, 127.0.0.1:7447.
name: mapdream

x-sim-build: &sim-build
  context: ..
  dockerfile: docker/Dockerfile.cpu
  target: sim

services:
  zenoh-router:
    # the official router (zenohd), the same 1.x protocol as the Python eclipse-zenoh
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    ports:
      - "127.0.0.1:7447:7447/tcp"
    healthcheck:
      # its REST plugin (port 8000 inside the container) answers the admin space
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 10s
      timeout: 3s
      retries: 5
      start_period: 10s

  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
      target: server
    image: mapdream-server:cpu
    restart: unless-stopped
    environment:
      MAPDREAM_CHECKPOINT_DIR: /checkpoints/default
      MAPDREAM_ZENOH_CONNECT: tcp/zenoh-router:7447
      MAPDREAM_ZENOH_LISTEN: "tcp/0.0.0.0:7447"
      MAPDREAM_ADMIN_TOKEN_FILE: /run/secrets/admin_token
    secrets:
      - admin_token
    volumes:
      - checkpoints:/checkpoints
      - runs:/runs:ro # checkpoints the trainer pushes, read where the trainer wrote them
    ports:
      - "127.0.0.1:8000:8000/tcp"
    depends_on:
      zenoh-router:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 120s

  trainer:
    build: *sim-build
    image: mapdream-sim:cpu
    command:
      - mapdream-trainer
      - rft
      - --init
      - /checkpoints/default
      - --out
      - /runs/rft
      - --push
      - http://server:8000
      - --admin-token-file
      - /run/secrets/admin_token
    secrets:
      - admin_token
    volumes:
      - checkpoints:/checkpoints:ro
      - runs:/runs
    depends_on:
      server:
        condition: service_healthy

  robot:
    build: *sim-build
    image: mapdream-sim:cpu
    command:
      - mapdream-client
      - --sim
      - --split
      - val_unseen
      - --episodes
      - "3"
      - --zenoh
      - tcp/zenoh-router:7447
      - --robot-id
      - robot1
    depends_on:
      server:
        condition: service_healthy

volumes:
  checkpoints: {} # starts as a copy of the image's /checkpoints (the shipped model)
  runs: {}

secrets:
  admin_token:
    environment: MAPDREAM_ADMIN_TOKEN
