# One eapshape replica with its SQLite database in a named volume.
#   docker compose -f deploy/docker-compose.yml up --build
services:
  eapshape:
    build: ..
    image: eapshape:latest
    ports:
      - "8080:8080"     # HTTP API
      - "50051:50051"   # gRPC API
    environment:
      EAPSHAPE_WORKERS: "2"
      EAPSHAPE_QUEUE_LIMIT: "10000"
      EAPSHAPE_GRACE_S: "30"
      RUST_LOG: info
    volumes:
      - eapshape-data:/data
    # Longer than EAPSHAPE_GRACE_S, so running jobs can finish on shutdown.
    stop_grace_period: 40s
    healthcheck:
      # The slim image has no curl: ask /readyz through bash's /dev/tcp.
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /readyz HTTP/1.0\\r\\n\\r\\n' >&3 && grep -q '200 OK' <&3"]
      interval: 10s
      timeout: 3s
      retries: 3
volumes:
  eapshape-data:
