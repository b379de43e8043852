# The dreamctl system: `docker compose --env-file deploy/.env up` (copy deploy/env.example first).
# Every service runs a `dreamctl` subcommand from the same image; tests/test_compose.py checks that
# each command exists and each environment variable is read by a settings class.
name: dreamctl

x-dreamctl: &dreamctl
  build: { context: ., dockerfile: deploy/Dockerfile.cpu }
  env_file: [deploy/.env]   # DREAMCTL_API_TOKEN guards mutations, DREAMCTL_API_READ_TOKEN reads (docs/api.md#authentication)
  volumes: [artifacts:/data]
  restart: unless-stopped

services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    restart: unless-stopped  # an outage is survived by the services (503 + Retry-After), then recovered
    volumes: [redis-data:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 10

  zenoh:   # auth + ACL (deploy/zenoh-router.json5): only user gateway puts cmd/task, only robot puts
    # state, operator puts estop/reset/start; users from deploy/zenoh-users.txt (copy the example)
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - "./deploy/zenoh-router.json5:/etc/zenoh/router.json5:ro"
      - "./deploy/zenoh-users.txt:/etc/zenoh/users.txt:ro"
    ports: ["7447:7447"]

  retarget-api:
    <<: *dreamctl
    command: ["serve", "retarget", "--host", "0.0.0.0", "--port", "8101"]
    ports: ["8101:8101"]
    depends_on: [redis]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8101/healthz')"]
      interval: 10s
      retries: 5

  retarget-worker:
    <<: *dreamctl
    command: ["retarget", "worker"]
    depends_on: [redis]
    deploy: { replicas: 2 }

  prior-api:   # starts with no model; train one (POST /v1/trainings), then name it per request or
    # make it the default with DREAMCTL_PRIOR_CHECKPOINTS in deploy/.env
    <<: *dreamctl
    command: ["serve", "prior", "--host", "0.0.0.0", "--port", "8102"]
    ports: ["8102:8102"]
    depends_on: [redis]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8102/healthz')"]
      interval: 10s
      retries: 5

  prior-worker:
    <<: *dreamctl
    command: ["prior", "worker"]
    depends_on: [redis]
    deploy: { replicas: 1 }

  prior-train-worker:   # POST /v1/trainings on prior-api: trains into /data/checkpoints/<model>
    <<: *dreamctl
    command: ["prior", "train-worker"]
    depends_on: [redis]
    deploy: { replicas: 1 }

  trainer-api:
    <<: *dreamctl
    command: ["serve", "trainer", "--host", "0.0.0.0", "--port", "8104"]
    ports: ["8104:8104"]
    depends_on: [redis]
    environment: { DREAMCTL_TRAINER_PRIOR_URL: "http://prior-api:8102" }
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8104/healthz')"]
      interval: 10s
      retries: 5

  trainer-worker:
    <<: *dreamctl
    command: ["trainer", "worker"]
    depends_on: [redis, prior-api]
    environment: { DREAMCTL_TRAINER_PRIOR_URL: "http://prior-api:8102" }
    deploy: { replicas: 1 }

  gateway:   # connects to the router as DREAMCTL_GATEWAY_ZENOH_USER (deploy/.env); never --insecure
    <<: *dreamctl
    command: ["serve", "gateway", "--host", "0.0.0.0", "--port", "8040"]
    ports: ["8040:8040"]
    depends_on: [zenoh]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8040/healthz')"]
      interval: 10s
      retries: 5

  # GPU hosts: `docker compose --profile gpu up` adds CUDA workers (deploy/Dockerfile.cuda) that
  # take jobs from the same streams as the CPU workers (scale those to 0 to use only the GPU).
  retarget-worker-gpu:
    <<: *dreamctl
    build: { context: ., dockerfile: deploy/Dockerfile.cuda }
    profiles: ["gpu"]
    command: ["retarget", "worker"]
    depends_on: [redis]
    deploy: { resources: { reservations: { devices: [{ driver: nvidia, count: 1, capabilities: [gpu] }] } } }

  prior-worker-gpu:
    <<: *dreamctl
    build: { context: ., dockerfile: deploy/Dockerfile.cuda }
    profiles: ["gpu"]
    command: ["prior", "worker"]
    depends_on: [redis]
    deploy: { resources: { reservations: { devices: [{ driver: nvidia, count: 1, capabilities: [gpu] }] } } }

volumes:
  redis-data:
  artifacts:
