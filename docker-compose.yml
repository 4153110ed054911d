# BREATH-VL navigator stack in containers: redis, the gateway (gRPC Track + REST),
# perception, registration, vlm and the QA job worker, all from ONE image
# (deploy/Dockerfile), each with its own `command:` and health check.
#
#   python3 scripts/stack.py token     # once: the API token, out/stack/api-token (for
#                                      # the client) and out/stack/secrets/api-token
#                                      # (the compose secret; its folder is mode 700),
#                                      # and Redis' password, out/stack/secrets/redis-password
#   docker-compose up -d --build       # gRPC on 127.0.0.1:50051, REST on 127.0.0.1:8080
#   breathvl-client patients upload --id P --mesh airway.ply --centerline centerline.json
#   docker-compose --profile gpu up -d # + perception-gpu (ONNX on CUDA); point the
#                                      # gateway at it: BREATHVL_PERCEPTION_HOST=perception-gpu
#   docker-compose --profile demo run --rm demo   # the phantom demo through the containers
#   BREATHVL_VLM_MODEL_DIR=/srv/models/brea-vl BREATHVL_VLM_HOST=vlm-openai \
#     docker-compose --profile vlm-gpu up -d      # + vllm (the hospital's BREA-VL checkpoint,
#                                                 # mounted read-only, on a GPU) and
#                                                 # vlm-openai (the vlm service, backend openai)
#   BREATHVL_VLM_HOST=vlm-served docker-compose --profile vlm-cpu up -d --build
#                                                 # + vlm-engine (the shipped VLM served by
#                                                 # `breathvl vlm serve`, transformers serve on
#                                                 # CPU; image breathvl-vlm:0.1.0) and
#                                                 # vlm-served (the vlm service, backend openai)
#
# Networks: `internal` (internal: true, no way in or out) holds redis and every
# service; only the gateway also joins `public`, the one network with published
# ports (on BREATHVL_PUBLISH_ADDR, default 127.0.0.1; 0.0.0.0 to serve the tower).
# Redis persists with AOF into the `redis-data` volume; job uploads and results live
# in `jobs-data`, shared by the gateway and the worker. Redis requires a password
# (`requirepass`, the secret `redis_password`); every service reads it from
# BREATHVL_REDIS_PASSWORD_FILE and puts it into BREATHVL_REDIS_URL. docs/security.md
# has the threat model.

x-service: &service
  image: breathvl:0.1.0
  build:
    context: .
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  networks: [internal]
  security_opt: ["no-new-privileges:true"]
  cap_drop: [ALL]
  secrets: [redis_password]
  depends_on:
    redis:
      condition: service_healthy

x-env: &env
  BREATHVL_BIND: 0.0.0.0
  BREATHVL_REDIS_URL: redis://redis:6379/0
  BREATHVL_REDIS_PASSWORD_FILE: /run/secrets/redis_password
  BREATHVL_LOG_LEVEL: ${BREATHVL_LOG_LEVEL:-INFO}
  # OpenBLAS threads sleep at once after a call instead of spinning (docs/configuration.md)
  OPENBLAS_THREAD_TIMEOUT: "4"

x-healthcheck: &healthcheck
  interval: 10s
  timeout: 5s
  retries: 5
  start_period: 60s

services:
  redis:
    image: redis:7
    # the password from the secret, never empty (redis overwrites its command line with
    # its process title once started); protected mode refuses other hosts should it
    # ever run without one; the image's entrypoint then drops to the redis user
    command:
      - sh
      - -c
      - >-
        pw="$$(cat /run/secrets/redis_password)";
        [ -n "$$pw" ] || { echo "redis: the secret redis_password is empty" >&2; exit 1; };
        exec docker-entrypoint.sh redis-server --requirepass "$$pw" --protected-mode yes
        --appendonly yes --appendfsync everysec --save ""
    restart: unless-stopped
    secrets: [redis_password]
    volumes:
      - redis-data:/data
    networks: [internal]
    security_opt: ["no-new-privileges:true"]
    healthcheck:
      test: ["CMD-SHELL",
             "REDISCLI_AUTH=\"$$(cat /run/secrets/redis_password)\" redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10

  perception:
    <<: *service
    command: ["python", "-m", "services.perception"]
    environment:
      <<: *env
      BREATHVL_PERCEPTION_PORT: "50052"
      BREATHVL_DEPTH_BACKEND: ${BREATHVL_DEPTH_BACKEND:-auto}
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "services.common.healthcheck", "50052"]

  registration:
    <<: *service
    command: ["python", "-m", "services.registration"]
    environment:
      <<: *env
      BREATHVL_REGISTRATION_PORT: "50053"
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "services.common.healthcheck", "50053"]

  vlm:
    <<: *service
    command: ["python", "-m", "services.vlm"]
    environment:
      <<: *env
      BREATHVL_VLM_PORT: "50054"
      BREATHVL_SEMANTIC_BACKEND: ${BREATHVL_SEMANTIC_BACKEND:-atlas}
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "services.common.healthcheck", "50054"]

  gateway:
    <<: *service
    command: ["python", "-m", "services.gateway"]
    environment:
      <<: *env
      BREATHVL_GRPC_PORT: "50051"
      BREATHVL_REST_PORT: "8080"
      BREATHVL_API_TOKEN_FILE: /run/secrets/api_token
      BREATHVL_PERCEPTION_TARGET: ${BREATHVL_PERCEPTION_HOST:-perception}:50052
      BREATHVL_REGISTRATION_TARGET: registration:50053
      BREATHVL_VLM_TARGET: ${BREATHVL_VLM_HOST:-vlm}:50054
      BREATHVL_DATA_DIR: /data
    secrets: [api_token, redis_password]
    volumes:
      - jobs-data:/data
    ports:
      - "${BREATHVL_PUBLISH_ADDR:-127.0.0.1}:${BREATHVL_GRPC_PORT:-50051}:50051"
      - "${BREATHVL_PUBLISH_ADDR:-127.0.0.1}:${BREATHVL_REST_PORT:-8080}:8080"
    networks: [internal, public]
    depends_on:
      redis:
        condition: service_healthy
      perception:
        condition: service_healthy
      registration:
        condition: service_healthy
      vlm:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "services.common.healthcheck", "50051"]

  worker:
    <<: *service
    command: ["python", "-m", "services.worker"]
    environment:
      <<: *env
      BREATHVL_DATA_DIR: /data
    volumes:
      - jobs-data:/data
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "services.common.healthcheck", "--rq-worker"]

  # -- profile gpu: perception with an ONNX depth model on CUDA --------------------
  perception-gpu:
    <<: *service
    image: breathvl:0.1.0-gpu
    build:
      context: .
      dockerfile: deploy/Dockerfile
      args:
        ONNX_GPU: "1"
    profiles: [gpu]
    command: ["python", "-m", "services.perception"]
    environment:
      <<: *env
      BREATHVL_PERCEPTION_PORT: "50052"
      BREATHVL_DEPTH_BACKEND: ${BREATHVL_GPU_DEPTH_BACKEND:-onnx}
      BREATHVL_DEPTH_MODEL: /models/${BREATHVL_DEPTH_MODEL_FILE:-depth.onnx}
      BREATHVL_ONNX_PROVIDERS: CUDAExecutionProvider,CPUExecutionProvider
    volumes:
      - ${BREATHVL_MODELS_DIR:-./models}:/models:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "services.common.healthcheck", "50052"]

  # -- profile vlm-gpu: BREA-VL served by vLLM, and the vlm service asking it ---------
  # The checkpoint directory (config.json, weights, tokenizer, InternVL's remote code)
  # is mounted read-only; nothing is downloaded (the internal network has no way out).
  # Point the gateway at vlm-openai with BREATHVL_VLM_HOST=vlm-openai.
  vllm:
    image: ${BREATHVL_VLLM_IMAGE:-vllm/vllm-openai:v0.11.0}
    profiles: [vlm-gpu]
    restart: unless-stopped
    networks: [internal]
    security_opt: ["no-new-privileges:true"]
    entrypoint: ["vllm", "serve"]
    command:
      - /models/brea-vl
      - --served-model-name
      - ${BREATHVL_VLM_MODEL:-brea-vl}
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --trust-remote-code
      - --dtype
      - bfloat16
      - --max-model-len
      - "4096"
      - --limit-mm-per-prompt
      - '{"image": 1, "video": 0}'
      - --structured-outputs-config.backend
      - xgrammar
      - --gpu-memory-utilization
      - ${BREATHVL_VLLM_GPU_MEMORY:-0.5}
    environment:
      HF_HUB_OFFLINE: "1"
      TRANSFORMERS_OFFLINE: "1"
      VLLM_NO_USAGE_STATS: "1"
      DO_NOT_TRACK: "1"
    volumes:
      - ${BREATHVL_VLM_MODEL_DIR:-./models/brea-vl}:/models/brea-vl:ro
      - vllm-cache:/root/.cache
    shm_size: 4gb
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "python3", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 600s

  vlm-openai:
    <<: *service
    profiles: [vlm-gpu]
    command: ["python", "-m", "services.vlm"]
    environment:
      <<: *env
      BREATHVL_VLM_PORT: "50054"
      BREATHVL_SEMANTIC_BACKEND: openai
      BREATHVL_VLM_BASE_URL: http://vllm:8000/v1
      BREATHVL_VLM_MODEL: ${BREATHVL_VLM_MODEL:-brea-vl}
      BREATHVL_VLM_TIMEOUT_S: ${BREATHVL_VLM_TIMEOUT_S:-5}
    depends_on:
      redis:
        condition: service_healthy
      vllm:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "services.common.healthcheck", "50054"]

  # -- profile vlm-cpu: the shipped VLM on CPU, and the vlm service asking it ---------
  # `breathvl vlm serve` runs the existing engine `transformers serve` on the model
  # shipped in the package (make vlm), on CPU; its model id is the shipped card's name
  # and version. Point the gateway at vlm-served with BREATHVL_VLM_HOST=vlm-served.
  vlm-engine:
    <<: *service
    image: breathvl-vlm:0.1.0
    build:
      context: .
      dockerfile: deploy/Dockerfile
      args:
        VLM: "1"
    profiles: [vlm-cpu]
    depends_on: {}
    secrets: []
    command: ["breathvl", "vlm", "serve", "--host", "0.0.0.0", "--port", "8000",
              "--threads", "${BREATHVL_VLM_ENGINE_THREADS:-2}"]
    environment:
      HF_HUB_OFFLINE: "1"
      HOME: /tmp
      TMPDIR: /tmp
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 120s

  vlm-served:
    <<: *service
    profiles: [vlm-cpu]
    command: ["python", "-m", "services.vlm"]
    environment:
      <<: *env
      BREATHVL_VLM_PORT: "50054"
      BREATHVL_SEMANTIC_BACKEND: openai
      BREATHVL_VLM_BASE_URL: http://vlm-engine:8000/v1
      # the first line of `breathvl vlm serve`: the shipped card's name-version
      BREATHVL_VLM_MODEL: ${BREATHVL_VLM_SERVED_MODEL:-breathvl-vlm-1.0.0}
      BREATHVL_VLM_TIMEOUT_S: ${BREATHVL_VLM_TIMEOUT_S:-5}
    depends_on:
      redis:
        condition: service_healthy
      vlm-engine:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "services.common.healthcheck", "50054"]

  # -- profile demo: the phantom demo through the running containers ---------------
  # docker-compose --profile demo run --rm --user "$(id -u):$(id -g)" demo
  demo:
    image: breathvl:0.1.0
    profiles: [demo]
    networks: [public]
    depends_on:
      gateway:
        condition: service_healthy
    environment:
      BREATHVL_GATEWAY: gateway:50051
      BREATHVL_REST: http://gateway:8080
      BREATHVL_API_TOKEN_FILE: /run/secrets/api_token
      MPLCONFIGDIR: /tmp/matplotlib
    secrets: [api_token]
    volumes:
      - ./out/docker-demo:/out
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        set -e;
        [ -f /out/case/case.json ] || breathvl sim case --seed 7 --frames 300 --out /out/case;
        breathvl-client patients upload --id demo-phantom
        --mesh /out/case/airway.ply --centerline /out/case/centerline.json;
        breathvl-client track --patient demo-phantom --video /out/case/video.mp4
        --camera /out/case/camera.json --out /out/result --fast --schedule replay --format png;
        breathvl eval --case /out/case --result /out/result;
        breathvl report --case /out/case --result /out/result --out /out/report.html

networks:
  internal:
    internal: true
  public: {}

volumes:
  redis-data: {}
  jobs-data: {}
  vllm-cache: {}

secrets:
  api_token:
    file: ${BREATHVL_API_TOKEN_SECRET:-./out/stack/secrets/api-token}
  redis_password:
    file: ${BREATHVL_REDIS_PASSWORD_SECRET:-./out/stack/secrets/redis-password}
