# Two eapshape replicas sharing one PostgreSQL database.
#   docker compose -f deploy/docker-compose.yml up --build
x-eapshape: &eapshape
  build: ..
  image: eapshape:latest
  depends_on:
    db:
      condition: service_healthy
    keys:
      condition: service_completed_successfully
  environment: &env
    DATABASE_URL: postgres://eapshape:eapshape@db:5432/eapshape
    EAPSHAPE_WORKERS: "2"
    EAPSHAPE_QUEUE_LIMIT: "10000"
    EAPSHAPE_GRACE_S: "30"
    EAPSHAPE_LEASE_S: "15"
    RUST_LOG: info
  # Longer than EAPSHAPE_GRACE_S, so running jobs can finish on shutdown.
  stop_grace_period: 40s
  healthcheck:
    # Ready: the database answers and every worker is alive.
    test: ["CMD", "eapshape", "probe", "http://127.0.0.1:8080/readyz"]
    interval: 10s
    timeout: 3s
    retries: 3

services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: eapshape
      POSTGRES_PASSWORD: eapshape
      POSTGRES_DB: eapshape
    volumes:
      - eapshape-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "eapshape", "-d", "eapshape"]
      interval: 5s
      timeout: 3s
      retries: 10

  # The replicas listen beyond loopback, so they need an API key to start:
  # this makes one for tenant "lab" first. The key is the last line of
  # `docker compose -f deploy/docker-compose.yml logs keys` (each `up` makes
  # another; `docker compose run --rm keys keys list`, `... keys revoke ID`).
  keys:
    build: ..
    image: eapshape:latest
    depends_on:
      db:
        condition: service_healthy
    environment:
      DATABASE_URL: postgres://eapshape:eapshape@db:5432/eapshape
    command: ["keys", "create", "--tenant", "lab"]
    restart: "no"

  eapshape-1:
    <<: *eapshape
    ports:
      - "8081:8080"     # HTTP API
      - "50052:50051"   # gRPC API

  eapshape-2:
    <<: *eapshape
    ports:
      - "8082:8080"
      - "50053:50051"

volumes:
  eapshape-db:
