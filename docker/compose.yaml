# One uspc server and N workers on SafetyPointCircle1-v0, SQLite on a named volume.
#   docker compose -f docker/compose.yaml up --build            # 2 workers
#   USPC_WORKERS=4 USPC_RUN=circle2 docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml up --scale worker=8   # or scale explicitly
# Untested on the development machines (no Docker engine there): it is parsed, not run.
name: uspc

services:
  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: uspc-server:latest
    environment:
      # Passed through only when set in the shell (or an .env file): then every RPC needs it.
      - USPC_TOKEN
      # TLS on both ports when set: paths inside the container (mount the PEM files, e.g. a
      # `volumes:` entry `./tls:/tls:ro`); the certificate must name `server` for the workers.
      - USPC_TLS_CERT
      - USPC_TLS_KEY
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:8080:8080"
    volumes:
      - uspc-data:/data
    restart: unless-stopped

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile.worker
    image: uspc-worker:latest
    command:
      - --server
      - server:50051
      - --run
      - ${USPC_RUN:-circle}
      - --env
      - ${USPC_ENV:-SafetyPointCircle1-v0}
      - --num-envs
      - "${USPC_NUM_ENVS:-4}"
    environment:
      - USPC_TOKEN
      # The CA of the server's certificate (a mounted path): `server:50051` then means TLS.
      - USPC_TLS_CA
    depends_on:
      server:
        condition: service_healthy
    deploy:
      replicas: ${USPC_WORKERS:-2}
    # The worker reconnects by itself while the server restarts; this covers a crash.
    restart: on-failure
    stop_signal: SIGINT

volumes:
  uspc-data: {}
