# LabPour as containers: the four services, and the demo (profile "demo") run against them.
#   docker compose up -d --build                      the services, healthy once every /ready answers
#   docker compose --profile demo run --rm demo       the demo; its report lands in ./reports/demo
# The same stack runs as local processes with `make up` (stack.toml); tests/test_deployment.py keeps the two in
# agreement and `make compose-test` runs all of it on a Docker engine. Ports are published on the host's loopback.
# Works with Compose v2 (`docker compose`) and v1 (`docker-compose` 1.28 or later).

x-ready-check: &ready-check
  interval: 10s
  timeout: 3s
  start_period: 30s
  retries: 6

services:
  vision:
    build:
      context: .
      dockerfile: services/vision/Dockerfile
      args: {BASE_IMAGE: "${LABPOUR_BASE_IMAGE:-python:3.11-slim}"}
    image: labpour/vision:0.1.0
    command: ["python", "-m", "labpour.vision"]
    environment:
      LABPOUR_VISION_HOST: 0.0.0.0
      LABPOUR_VISION_PORT: "8001"
      LABPOUR_VISION_STATE_DIR: /var/lib/labpour
      LABPOUR_VISION_AUTH_TOKENS: ${LABPOUR_TOKENS:-}
    ports: ["127.0.0.1:8001:8001"]
    healthcheck:
      <<: *ready-check
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/ready', timeout=3)"]

  pour-planner:
    build:
      context: .
      dockerfile: services/pour-planner/Dockerfile
      args: {BASE_IMAGE: "${LABPOUR_BASE_IMAGE:-python:3.11-slim}"}
    image: labpour/pour-planner:0.1.0
    command: ["python", "-m", "labpour.planner"]
    environment:
      LABPOUR_PLANNER_HOST: 0.0.0.0
      LABPOUR_PLANNER_PORT: "8002"
      LABPOUR_PLANNER_STATE_DIR: /var/lib/labpour
      LABPOUR_PLANNER_AUTH_TOKENS: ${LABPOUR_TOKENS:-}
    ports: ["127.0.0.1:8002:8002"]
    healthcheck:
      <<: *ready-check
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8002/ready', timeout=3)"]

  robot-gateway:
    build:
      context: .
      dockerfile: services/robot-gateway/Dockerfile
      args: {BASE_IMAGE: "${LABPOUR_BASE_IMAGE:-python:3.11-slim}"}
    image: labpour/robot-gateway:0.1.0
    command: ["python", "-m", "labpour.gateway"]
    environment:
      LABPOUR_GATEWAY_HOST: 0.0.0.0
      LABPOUR_GATEWAY_PORT: "8003"
      LABPOUR_GATEWAY_UR_BIND_HOST: 0.0.0.0
      LABPOUR_GATEWAY_STATE_DIR: /var/lib/labpour
      LABPOUR_GATEWAY_AUTH_TOKENS: ${LABPOUR_TOKENS:-}
      # The twin at five times real time, as `make demo` runs it; LABPOUR_TWIN_SPEED=1 for real time.
      LABPOUR_GATEWAY_SPEED_FACTOR: ${LABPOUR_TWIN_SPEED:-5}
    ports:
      - "127.0.0.1:8003:8003"
      - "127.0.0.1:29999:29999"
      - "127.0.0.1:30001:30001"
      - "127.0.0.1:30002:30002"
      - "127.0.0.1:30003:30003"
      - "127.0.0.1:30004:30004"
    volumes: ["gateway-state:/var/lib/labpour"]
    healthcheck:
      <<: *ready-check
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8003/ready', timeout=3)"]

  orchestrator:
    build:
      context: .
      dockerfile: services/orchestrator/Dockerfile
      args: {BASE_IMAGE: "${LABPOUR_BASE_IMAGE:-python:3.11-slim}"}
    image: labpour/orchestrator:0.1.0
    command: ["python", "-m", "labpour.orchestrator"]
    environment:
      LABPOUR_ORCHESTRATOR_HOST: 0.0.0.0
      LABPOUR_ORCHESTRATOR_PORT: "8000"
      LABPOUR_ORCHESTRATOR_STATE_DIR: /var/lib/labpour
      LABPOUR_ORCHESTRATOR_AUTH_TOKENS: ${LABPOUR_TOKENS:-}
      LABPOUR_ORCHESTRATOR_VISION_URL: http://vision:8001
      LABPOUR_ORCHESTRATOR_PLANNER_URL: http://pour-planner:8002
      LABPOUR_ORCHESTRATOR_GATEWAY_URL: http://robot-gateway:8003
    ports: ["127.0.0.1:8000:8000"]
    volumes: ["orchestrator-db:/var/lib/labpour"]
    depends_on:
      vision: {condition: service_healthy}
      pour-planner: {condition: service_healthy}
      robot-gateway: {condition: service_healthy}
    healthcheck:
      <<: *ready-check
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/ready', timeout=3)"]

  # The demo: change media, then analyse growth, through the orchestrator's public API; writes
  # ./reports/demo/index.html. It runs as LABPOUR_UID:LABPOUR_GID (default 1000:1000) so that the report belongs
  # to the user who runs it: `mkdir -p reports/demo` first, and set both to `id -u` / `id -g` if yours differ.
  demo:
    profiles: ["demo"]
    build:
      context: .
      dockerfile: services/orchestrator/Dockerfile
      args: {BASE_IMAGE: "${LABPOUR_BASE_IMAGE:-python:3.11-slim}", EXTRAS: "[report]"}
    image: labpour/demo:0.1.0
    command: ["python", "-m", "labpour.orchestrator.demo", "--orchestrator-url", "http://orchestrator:8000",
              "--gateway-url", "http://robot-gateway:8003", "--out", "/reports", "--speed", "${LABPOUR_TWIN_SPEED:-5}"]
    user: "${LABPOUR_UID:-1000}:${LABPOUR_GID:-1000}"
    environment:
      HOME: /tmp
      MPLCONFIGDIR: /tmp/matplotlib
    restart: "no"
    healthcheck: {disable: true}  # a one-shot run, not a service: the image's orchestrator check does not apply
    volumes: ["./reports/demo:/reports"]
    depends_on:
      orchestrator: {condition: service_healthy}

volumes:
  orchestrator-db:
  gateway-state:
