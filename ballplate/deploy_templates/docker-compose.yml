# The ballplate stack, one container per process, all Zenoh clients of one router (issue #5).
#
#   BALLPLATE_RUN_DIR=/abs/path/to/run docker compose -f deploy/docker-compose.yml up \
#       --abort-on-container-exit --exit-code-from high-level
#
# The run directory holds config/<process>.json (written by `ballplate deploy init DIR`, which writes this
# file, the configs, the credentials and a .env into DIR from the installed package, or by
# deploy/container_run.py) and receives every output (ground_truth.csv, plan.json, estimates.csv, ...).
# The image: `compose build` (the build: entries, context $BALLPLATE_BUILD_CONTEXT, default the checkout
# this file is in) or built beforehand (deploy/podman-run.sh: podman build; pull_policy: never, no registry).
# Secured variant (user/password + access control):
#   -f deploy/docker-compose.yml -f deploy/secure/docker-compose.secure.yml
# Restart policies: the router comes back unless stopped (the clients reconnect); servo and high level
# restart on failure (the high level resumes from its checkpoint); the robot process is never restarted
# behind its back: it is the one that decides what is safe for the arm (a crashed robot process is a stop).
# Healthchecks: the router accepts TCP on 7447; the others hold their liveliness token on the bus
# (`ballplate deploy health NAME`). Relative paths are relative to this file's directory.
name: ballplate

x-ballplate: &ballplate
  image: ${BALLPLATE_IMAGE:-localhost/ballplate:latest}
  pull_policy: never
  build:
    context: ${BALLPLATE_BUILD_CONTEXT:-..}
    dockerfile: deploy/Dockerfile
  restart: on-failure:5            # bounded: a config error must not restart forever
  init: false                      # our processes handle SIGTERM (ballplate.bus.stop_on_signals)
  stop_signal: SIGTERM
  stop_grace_period: 15s           # a clean close of the Zenoh session, then the run's files are flushed
  networks: [bus]
  environment: &environment
    BALLPLATE_ZENOH_CONNECT: tcp/router:7447     # services find the router by its service name
    BALLPLATE_NAMESPACE: ${BALLPLATE_NAMESPACE:-ballplate}
    BALLPLATE_LOG: ${BALLPLATE_LOG:-INFO}
    RUST_LOG: ${RUST_LOG:-error}
  volumes:
    - ${BALLPLATE_RUN_DIR:-./run}/config:/config:ro
    - ${BALLPLATE_RUN_DIR:-./run}:/run-dir
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    <<: *ballplate
    command: ["service", "router", "--config", "/config/router.json"]
    environment:                                 # the router connects to nobody
      BALLPLATE_NAMESPACE: ${BALLPLATE_NAMESPACE:-ballplate}
      BALLPLATE_LOG: ${BALLPLATE_LOG:-INFO}
      RUST_LOG: ${RUST_LOG:-error}
    volumes:
      - ${BALLPLATE_RUN_DIR:-./run}/config:/config:ro
      - ${BALLPLATE_RUN_DIR:-./run}:/run-dir
      - ./router.json5:/etc/ballplate/router.json5:ro
    expose: ["7447"]
    depends_on: {}
    restart: unless-stopped
    healthcheck:                                 # the router accepts TCP connections on 7447
      # no spaces inside the arguments: podman 4.3's Docker API re-splits CMD arguments on spaces
      test: ["CMD", "python3", "-c", "__import__('socket').create_connection(('127.0.0.1',7447),1).close()"]
      interval: 1s
      timeout: 3s
      retries: 60
      start_period: 60s

  robot:                                         # simulated robot: physics, cameras, lockstep master
    <<: *ballplate
    command: ["service", "robot", "--config", "/config/robot.json"]
    depends_on:                                  # the clock starts once the bus is being recorded
      router:
        condition: service_healthy
      recorder:
        condition: service_healthy
    restart: "no"                                # the robot process decides safety itself: no blind restart
    healthcheck: &node_health                    # its liveliness token is on the bus (a probe session)
      test: ["CMD", "ballplate", "deploy", "health", "robot"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 120s                         # pybullet, URDF, renderer: slow on a loaded machine

  servo:                                         # 5 ms joint servo
    <<: *ballplate
    command: ["service", "servo", "--config", "/config/servo.json"]
    healthcheck:
      <<: *node_health
      test: ["CMD", "ballplate", "deploy", "health", "servo"]

  high-level:                                    # vision, planner, controller; its exit ends the run
    <<: *ballplate
    command: ["service", "high-level", "--config", "/config/high-level.json"]
    healthcheck:
      <<: *node_health
      test: ["CMD", "ballplate", "deploy", "health", "high-level"]

  recorder:                                      # bus.mcap: every message of the bus (no launcher records it here)
    <<: *ballplate
    command: ["service", "recorder", "--config", "/config/recorder.json"]
    healthcheck:
      <<: *node_health
      test: ["CMD", "ballplate", "deploy", "health", "recorder"]

networks:
  bus:
    driver: bridge
