# docker compose -f docker/compose.yaml up --build
# Serves the bundled policies on http://127.0.0.1:8080 (docs at /docs).
services:
  rlattack:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: rlattack:latest
    ports:
      - "127.0.0.1:8080:8080"
    environment:
      RAYON_NUM_THREADS: "1"
      RLATTACK_LOG_FORMAT: json
      # RLATTACK_WORKERS: "2"
      # RLATTACK_MAX_CONCURRENT: "8"
      # RLATTACK_REQUEST_TIMEOUT: "30"
      # Uncomment to guard PUT/DELETE /v1/policies/{id} (the file's first line is the key):
      # RLATTACK_API_KEY_FILE: /run/secrets/rlattack_api_key
    # To serve your own policies instead of the bundled ones:
    # volumes:
    #   - ./my-policies:/app/policies:ro
    read_only: true
    tmpfs:
      - /tmp   # PyTorch-zip uploads are staged here while they load
    stop_signal: SIGTERM
    stop_grace_period: 45s   # longer than the request deadline, so requests in flight finish
    restart: unless-stopped
