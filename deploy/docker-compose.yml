# The ballplate stack, one container per process, all Zenoh clients of one router (issue #5).
#
#   BALLPLATE_RUN_DIR=/abs/path/to/run docker compose -f deploy/docker-compose.yml up \
#       --abort-on-container-exit --exit-code-from high-level
#
# The run directory holds config/<process>.json (written by the launcher, as for a local run) and
# receives every output (ground_truth.csv, plan.json, estimates.csv, ...). The image is built
# beforehand (deploy/Dockerfile; `compose build` would ask a registry for buildkit here), hence
# pull_policy: never. Secured variant (user/password + access control):
#   -f deploy/docker-compose.yml -f deploy/secure/docker-compose.secure.yml
# deploy/podman-run.sh runs all of it under podman. Relative paths are relative to this directory.
name: ballplate

x-ballplate: &ballplate
  image: ${BALLPLATE_IMAGE:-localhost/ballplate:latest}
  pull_policy: never
  restart: "no"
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

  servo:                                         # 5 ms joint servo
    <<: *ballplate
    command: ["service", "servo", "--config", "/config/servo.json"]

  high-level:                                    # vision, planner, controller; its exit ends the run
    <<: *ballplate
    command: ["service", "high-level", "--config", "/config/high-level.json"]

networks:
  bus:
    driver: bridge
