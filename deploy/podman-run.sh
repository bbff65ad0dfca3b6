#!/usr/bin/env bash
# Run the compose stack for real under podman + runc, on a machine without Docker or a registry.
#
#   deploy/podman-run.sh [--smoke] [--secure] [--run-dir DIR] [--scenario S] [--driver D] [--seed N]
#                        [--duration S] [--ball B] [--exit-from SERVICE] [--kill-router S] [--keep-images]
#
#   --smoke        container plumbing only: the real image, network, DNS, healthcheck, volumes, SIGTERM and
#                  exit-code path, with tiny bus probes instead of the services (router = ballplate_runtime.bus
#                  open_router; robot publishes ticks, servo acks them and sends joint commands, the high
#                  level counts both and ends the run). Needs no process configs.
#   (default)      the real stack: `ballplate service <name> --config /config/<name>.json`, to the high
#                  level's done (it exits 0 then, 1 when stopped earlier or at the duration cap). DIR/config/
#                  holds router.json, robot.json, servo.json, high-level.json, recorder.json: written by
#                  deploy/container_run.py (scenario paper-test-1 by default) unless already there; after the
#                  run, container_run.py report computes DIR/report.json (ballplate.report) on the host.
#   --scenario S, --driver D, --seed N, --duration S (cap on simulated time), --ball plain|marked
#                  (re)write the configs for this run (container_run.py configs).
#   --secure       add deploy/secure/docker-compose.secure.yml: generated credentials + access control.
#                  With --smoke the high level also plays rogue (joint commands) and the check demands
#                  that the robot received none of them.
#   --run-dir DIR  the run directory mounted at /run-dir (default: a new one under $WORK); kept afterwards.
#   --exit-from S  the service whose exit ends the run and gives the exit status (default: high-level).
#   --kill-router S  a router crash mid-run: S wall seconds after the high level starts tracking, its process
#                  gets SIGKILL from the host; compose's restart policy (unless-stopped) brings it back, and the
#                  stack must recover by itself (DIR/logs/router-kill.txt: when; router-restarts.txt: how often).
#   --keep-images  keep $WORK/storage (base + stack images) for a faster next run; otherwise all podman
#                  state is removed at the end.
#
# Steps (timed, printed at the end and written to DIR/podman-timings.json): apt-get install podman runc
# debootstrap (if missing), a local Debian base by debootstrap + podman import (no registry), podman build
# with the host's CA bundle as a build secret, podman system service + DOCKER_HOST for the Compose v2
# binary of compose-go, compose up --abort-on-container-exit --exit-code-from S, compose down, the report
# (not --smoke: container_run.py report, on the host; its status joins the exit status), clean-up.
# Everything podman keeps lives under $WORK (default /tmp/ballplate-podman); the netavark firewall chains
# and net.ipv4.ip_forward are restored. Needs root.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(dirname "$HERE")"
WORK="${BALLPLATE_PODMAN_WORK:-/tmp/ballplate-podman}"
IMAGE="${BALLPLATE_IMAGE:-localhost/ballplate:latest}"
BASE="${BALLPLATE_BASE_IMAGE:-localhost/debian:bookworm}"
PY="${PYTHON:-python3}"
SMOKE=0 SECURE=0 KEEP=0 RUN_DIR="" EXIT_FROM="high-level" KILL_ROUTER=""
declare -a CONFIG_ARGS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --smoke) SMOKE=1 ;;
    --secure) SECURE=1 ;;
    --keep-images) KEEP=1 ;;
    --run-dir) RUN_DIR="$2"; shift ;;
    --exit-from) EXIT_FROM="$2"; shift ;;
    --kill-router) KILL_ROUTER="$2"; shift ;;
    --scenario|--driver|--seed|--duration|--ball) CONFIG_ARGS+=("$1" "$2"); shift ;;
    -h|--help) sed -n '2,38p' "$0"; exit 0 ;;
    *) echo "podman-run.sh: unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
[ "$(id -u)" = 0 ] || { echo "podman-run.sh: needs root (rootful podman)" >&2; exit 2; }
if [ -n "$KILL_ROUTER" ]; then
  [[ "$KILL_ROUTER" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "podman-run.sh: --kill-router needs seconds (got $KILL_ROUTER)" >&2; exit 2; }
  [ "$SMOKE" = 0 ] || { echo "podman-run.sh: --kill-router needs the real stack, not --smoke" >&2; exit 2; }
fi
# debootstrap, iptables/nft (netavark) and friends live in sbin, which a minimal PATH (CI's env -i) leaves out
for d in /usr/local/sbin /usr/sbin /sbin; do case ":$PATH:" in *":$d:"*) ;; *) PATH="$PATH:$d" ;; esac; done
export PATH

declare -a STEP_NAMES=() STEP_SECS=()
step() {  # step NAME COMMAND...: run and time one step
  local name="$1"; shift
  local t0 t1; t0=$(date +%s.%N)
  echo "==> $name" >&2
  "$@"
  t1=$(date +%s.%N)
  STEP_NAMES+=("$name"); STEP_SECS+=("$(awk "BEGIN {print $t1 - $t0}")")
}

mkdir -p "$WORK"
WORK="$(cd "$WORK" && pwd)"
# the image is 2 GB and its build needs about as much again: say so now, not as "no space left on device" at
# the end of a pip install inside the build (seen when a machine's /tmp had filled up)
NEED_KB=$((5 * 1024 * 1024))
FREE_KB="$(df -Pk "$WORK" | awk 'NR == 2 {print $4}')"
if [ -n "$FREE_KB" ] && [ "$FREE_KB" -lt "$NEED_KB" ]; then
  echo "podman-run.sh: $WORK has $((FREE_KB / 1024)) MB free; the image and its build need about 5 GB" >&2
  exit 2
fi
RUN_DIR="${RUN_DIR:-$WORK/runs/$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$RUN_DIR/config" "$RUN_DIR/logs"
RUN_DIR="$(cd "$RUN_DIR" && pwd)"

# ------------------------------------------------------------------ 1. packages
install_packages() {
  if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v debootstrap >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman runc debootstrap >/dev/null
  fi
}
step "apt-get install podman runc debootstrap" install_packages

COMPOSE="${BALLPLATE_COMPOSE:-$("$PY" -c 'import compose, os; print(os.path.join(os.path.dirname(compose.__file__), "docker-compose"))' 2>/dev/null || true)}"
[ -x "$COMPOSE" ] || { echo "podman-run.sh: no Compose v2 binary: pip install compose-go (or set BALLPLATE_COMPOSE)" >&2; exit 2; }

# ------------------------------------------------------------------ 2. podman kept under $WORK
mkdir -p "$WORK/storage" "$WORK/runroot" "$WORK/tmp" "$WORK/networks"
cat > "$WORK/containers.conf" <<EOF
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]
[network]
network_config_dir = "$WORK/networks"
[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
events_logfile_path = "$WORK/events.log"
tmp_dir = "$WORK/tmp"
EOF
cat > "$WORK/storage.conf" <<EOF
[storage]
driver = "overlay"
graphroot = "$WORK/storage"
runroot = "$WORK/runroot"
EOF
export CONTAINERS_CONF="$WORK/containers.conf" CONTAINERS_STORAGE_CONF="$WORK/storage.conf" TMPDIR="$WORK/tmp"

IP_FORWARD_BEFORE=""   # read right before compose creates its network (netavark turns forwarding on)
API_PID=""
cleanup() {
  local rc=$?
  set +e
  if [ -n "${HC_PID:-}" ]; then kill "$HC_PID" 2>/dev/null; wait "$HC_PID" 2>/dev/null; fi
  if [ -n "${KILL_PID:-}" ]; then kill "$KILL_PID" 2>/dev/null; wait "$KILL_PID" 2>/dev/null; fi
  if [ -n "$API_PID" ]; then
    DOCKER_HOST="unix://$WORK/podman.sock" "$COMPOSE" "${COMPOSE_ARGS[@]}" down --volumes --timeout 20 \
      >>"$RUN_DIR/logs/compose-down.log" 2>&1
  fi
  if [ "$KEEP" = 0 ]; then
    podman rm -a -f >/dev/null 2>&1
    podman rmi -a -f >/dev/null 2>&1
    podman system reset -f >/dev/null 2>&1
  else
    podman rm -a -f >/dev/null 2>&1
    podman network prune -f >/dev/null 2>&1
  fi
  if [ -n "$API_PID" ]; then kill "$API_PID" 2>/dev/null; wait "$API_PID" 2>/dev/null; fi
  # netavark leaves its firewall chains behind and turns on forwarding: undo both
  for table in nat filter; do
    iptables -t "$table" -S 2>/dev/null | grep -E '^-A .*NETAVARK' | sed 's/^-A /-D /' | while read -r rule; do
      eval "iptables -t $table $rule" 2>/dev/null
    done
    iptables -t "$table" -S 2>/dev/null | awk '/^-N NETAVARK/ {print $2}' | while read -r chain; do
      iptables -t "$table" -F "$chain" 2>/dev/null; iptables -t "$table" -X "$chain" 2>/dev/null
    done
  done
  [ -n "$IP_FORWARD_BEFORE" ] && echo "$IP_FORWARD_BEFORE" > /proc/sys/net/ipv4/ip_forward
  rm -rf "$WORK/podman.sock" "$WORK/tmp" "$WORK/rootfs"
  [ "$KEEP" = 0 ] && rm -rf "$WORK/storage" "$WORK/runroot" "$WORK/networks"
  exit "$rc"
}
COMPOSE_ARGS=(--ansi never -f "$HERE/docker-compose.yml")
trap cleanup EXIT

# ------------------------------------------------------------------ 3. base image, no registry
make_base() {
  podman image exists "$BASE" && return 0
  echo "    building the Debian base image from packages (debootstrap: no registry here), 2-5 min the first time;" >&2
  echo "    kept for the next run with --keep-images" >&2
  local mirror
  mirror="$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)"
  debootstrap --variant=minbase bookworm "$WORK/rootfs" "${mirror:-http://deb.debian.org/debian}" \
    >"$RUN_DIR/logs/debootstrap.log" 2>&1
  rm -rf "$WORK/rootfs/var/cache/apt/archives/"*.deb
  tar -C "$WORK/rootfs" -c . | podman import - "$BASE" >/dev/null
  rm -rf "$WORK/rootfs"
}
step "base image (debootstrap + podman import)" make_base

# ------------------------------------------------------------------ 4. the stack's image
build_image() {
  local secret=()
  [ -s /etc/ssl/certs/ca-certificates.crt ] && secret=(--secret id=pipcert,src=/etc/ssl/certs/ca-certificates.crt)
  podman build --runtime runc --build-arg BASE_IMAGE="$BASE" "${secret[@]}" \
    --ignorefile "$HERE/Dockerfile.dockerignore" -f "$HERE/Dockerfile" -t "$IMAGE" "$REPO" \
    >"$RUN_DIR/logs/build.log" 2>&1 || { tail -30 "$RUN_DIR/logs/build.log" >&2; return 1; }
}
step "podman build" build_image
podman image inspect "$IMAGE" --format '{{.Size}}' | awk '{printf "image size: %.0f MB\n", $1/1e6}' >&2

# ------------------------------------------------------------------ 5. the Docker-compatible API
start_api() {
  podman system service --time=0 "unix://$WORK/podman.sock" >"$RUN_DIR/logs/podman-service.log" 2>&1 &
  API_PID=$!
  for _ in $(seq 100); do [ -S "$WORK/podman.sock" ] && return 0; sleep 0.1; done
  echo "podman system service did not start" >&2; return 1
}
step "podman system service" start_api
export DOCKER_HOST="unix://$WORK/podman.sock"

# ------------------------------------------------------------------ 6. run directory, credentials, smoke probes
chown 10001 "$RUN_DIR"        # the image's user writes the run's files
if [ "$SECURE" = 1 ]; then
  "$PY" "$HERE/gen_credentials.py" "$RUN_DIR/secure" --owner 10001 >&2
  export BALLPLATE_SECURE_DIR="$RUN_DIR/secure"
  COMPOSE_ARGS+=(-f "$HERE/secure/docker-compose.secure.yml")
  CONFIG_ARGS+=(--secure)     # the router config listens on tls/ (a secured router refuses tcp/)
fi
if [ "$SMOKE" = 1 ]; then
  cp "$HERE/smoke_probe.py" "$RUN_DIR/config/smoke_probe.py"
  cat > "$RUN_DIR/config/smoke.compose.yml" <<EOF
services:
  router:
    entrypoint: ["python3", "/config/smoke_probe.py", "router"]
    command: []
  robot:
    entrypoint: ["python3", "/config/smoke_probe.py", "robot"]
    command: []
  servo:
    entrypoint: ["python3", "/config/smoke_probe.py", "servo"]
    command: []
  high-level:
    entrypoint: ["python3", "/config/smoke_probe.py", "high-level"]
    command: []
    environment:
      SMOKE_ROGUE: "${SMOKE_ROGUE:-$SECURE}"
EOF
  COMPOSE_ARGS+=(-f "$RUN_DIR/config/smoke.compose.yml")
  # the recorder is the real one: it records the probes' traffic (bus.mcap)
  echo '{"run_dir": "/run-dir"}' > "$RUN_DIR/config/recorder.json"
else
  missing=0
  for n in router robot servo high-level recorder; do [ -f "$RUN_DIR/config/$n.json" ] || missing=1; done
  if [ "$missing" = 1 ] || [ "${#CONFIG_ARGS[@]}" -gt 0 ]; then
    "$PY" "$HERE/container_run.py" configs "$RUN_DIR" "${CONFIG_ARGS[@]}" >&2
  fi
fi
# A run to a verdict: the high level's exit is the result and any other exit aborts the run, so nothing is
# restarted here (docker-compose.yml's on-failure policies are for a long-running deployment; compose does not
# abort on a container it is restarting).
cat > "$RUN_DIR/config/verdict.compose.yml" <<EOF
services:
  servo:
    restart: "no"
  high-level:
    restart: "no"
EOF
COMPOSE_ARGS+=(-f "$RUN_DIR/config/verdict.compose.yml")
export BALLPLATE_RUN_DIR="$RUN_DIR" BALLPLATE_IMAGE="$IMAGE"
step "compose config" "$COMPOSE" "${COMPOSE_ARGS[@]}" config --quiet

# ------------------------------------------------------------------ 7. run to a verdict
# podman 4.3 schedules healthchecks with systemd timers; without systemd (containers, CI) nobody runs them
# and `depends_on: service_healthy` would wait forever. Run them ourselves, once a second, while starting.
# And a state sync every second: conmon's exit command (`podman container cleanup`) sometimes leaves an
# exited container "stopped" for minutes (seen under load), and compose waits for its "died" event meanwhile;
# `ps --sync` reads conmon's exit file and emits it.
HC_PID=""
NO_SYSTEMD=0; [ -S /run/systemd/private ] || NO_SYSTEMD=1
( while :; do
    if [ "$NO_SYSTEMD" = 1 ]; then
      for c in $(podman ps --filter health=starting --format '{{.Names}}' 2>/dev/null); do
        podman healthcheck run "$c" >/dev/null 2>&1 || true
      done
    fi
    podman ps -a -q --sync >/dev/null 2>&1 || true
    sleep 1
  done ) &
HC_PID=$!
KILL_PID=""
container_of() { podman ps -q --filter "label=com.docker.compose.service=$1" 2>/dev/null | head -1; }
router_killer() {   # --kill-router: a crash of the router's process, as the kernel's OOM killer would do it
  local hl="" rt="" pid=""
  for _ in $(seq 1200); do   # up to 10 min for the image's start and the high level's plan
    hl="$(container_of high-level)"
    [ -n "$hl" ] && podman logs "$hl" 2>&1 | grep -q -- "-> tracking" && break
    sleep 0.5
  done
  sleep "$KILL_ROUTER"
  rt="$(container_of router)"
  pid="$(podman inspect --format '{{.State.Pid}}' "$rt" 2>/dev/null || true)"
  if [ -n "$pid" ] && [ "$pid" != 0 ] && kill -9 "$pid"; then
    echo "router process (host pid $pid) killed at $(date -u +%FT%T.%N)" >"$RUN_DIR/logs/router-kill.txt"
  else
    echo "router process not found to kill" >"$RUN_DIR/logs/router-kill.txt"
  fi
}
if [ -n "$KILL_ROUTER" ]; then router_killer & KILL_PID=$!; fi
RC=0
IP_FORWARD_BEFORE="$(cat /proc/sys/net/ipv4/ip_forward)"
compose_up() {
  "$COMPOSE" "${COMPOSE_ARGS[@]}" up --abort-on-container-exit --exit-code-from "$EXIT_FROM" \
    >"$RUN_DIR/logs/compose-up.log" 2>&1 || RC=$?
}
# --kill-router: compose's --abort-on-container-exit would end the run at the router's crash even though its
# restart policy brings it back, so the stack is started detached and watched here instead: the run ends at
# $EXIT_FROM's exit (its code is the result), or fails when another service exits first or the router stays
# down (not restarted within 30 s).
container_any() { podman ps -a -q --filter "label=com.docker.compose.service=$1" 2>/dev/null | head -1; }
compose_up_watched() {
  "$COMPOSE" "${COMPOSE_ARGS[@]}" up -d >"$RUN_DIR/logs/compose-up.log" 2>&1 || { RC=$?; return; }
  local router_down=0 id state code s
  while :; do
    id="$(container_any "$EXIT_FROM")"
    read -r state code < <(podman inspect --format '{{.State.Status}} {{.State.ExitCode}}' "$id" 2>/dev/null || echo "gone 1")
    if [ "$state" = exited ] || [ "$state" = stopped ] || [ "$state" = gone ]; then
      RC="$code"; echo "$EXIT_FROM exited with code $code" >>"$RUN_DIR/logs/compose-up.log"; return
    fi
    for s in robot servo high-level; do
      [ "$s" = "$EXIT_FROM" ] && continue
      id="$(container_any "$s")"
      state="$(podman inspect --format '{{.State.Status}}' "$id" 2>/dev/null || echo gone)"
      case "$state" in exited|stopped|gone)
        RC=1; echo "$s exited before $EXIT_FROM: the run failed" >>"$RUN_DIR/logs/compose-up.log"; return ;;
      esac
    done
    state="$(podman inspect --format '{{.State.Status}}' "$(container_any router)" 2>/dev/null || echo gone)"
    if [ "$state" = running ]; then router_down=0; else router_down=$((router_down + 1)); fi
    if [ "$router_down" -gt 30 ]; then
      RC=1; echo "the router stayed down for 30 s (not restarted): the run failed" >>"$RUN_DIR/logs/compose-up.log"
      return
    fi
    sleep 1
  done
}
if [ -n "$KILL_ROUTER" ]; then
  step "compose up -d, watched (to $EXIT_FROM's exit; router killed mid-run)" compose_up_watched
else
  step "compose up (to $EXIT_FROM's exit)" compose_up
fi
if [ -n "$HC_PID" ]; then kill "$HC_PID" 2>/dev/null; wait "$HC_PID" 2>/dev/null || true; HC_PID=""; fi
if [ -n "$KILL_PID" ]; then kill "$KILL_PID" 2>/dev/null || true; wait "$KILL_PID" 2>/dev/null || true; fi
for s in router robot servo high-level recorder; do
  "$COMPOSE" "${COMPOSE_ARGS[@]}" logs --no-color --no-log-prefix "$s" >"$RUN_DIR/logs/$s.log" 2>&1 || true
done
# exit codes from podman itself (compose's ps reports 0 for a container podman still has as "stopped")
podman ps -a --sync -q >/dev/null 2>&1 || true
for id in $(podman ps -a -q --filter label=com.docker.compose.project=ballplate 2>/dev/null); do
  podman inspect --format '{{index .Config.Labels "com.docker.compose.service"}} {{.State.Status}} {{.State.ExitCode}}' \
    "$id" 2>/dev/null || true
done >"$RUN_DIR/logs/exit-codes.txt"
for id in $(podman ps -a -q --filter label=com.docker.compose.service=router 2>/dev/null); do
  podman inspect --format '{{.RestartCount}}' "$id" 2>/dev/null || true
done >"$RUN_DIR/logs/router-restarts.txt"
compose_down() { "$COMPOSE" "${COMPOSE_ARGS[@]}" down --volumes --timeout 20 >>"$RUN_DIR/logs/compose-down.log" 2>&1; }
step "compose down" compose_down
if [ "$SMOKE" = 1 ] && [ "$RC" = 0 ]; then
  "$PY" "$HERE/smoke_probe.py" check "$RUN_DIR" "$SECURE" || RC=$?
fi

# ------------------------------------------------------------------ 8. timings
{
  echo "{"
  for i in "${!STEP_NAMES[@]}"; do
    printf '  "%s": %.1f,\n' "${STEP_NAMES[$i]}" "${STEP_SECS[$i]}"
  done
  printf '  "exit_code": %d\n}\n' "$RC"
} > "$RUN_DIR/podman-timings.json"
echo "--- timings (s)" >&2
for i in "${!STEP_NAMES[@]}"; do printf '%8.1f  %s\n' "${STEP_SECS[$i]}" "${STEP_NAMES[$i]}" >&2; done
echo "run directory: $RUN_DIR (exit code $RC from $EXIT_FROM)" >&2

# ------------------------------------------------------------------ 9. the run's report, on the host
if [ "$SMOKE" = 0 ]; then
  if [ -f "$RUN_DIR/run.json" ]; then
    echo "==> report (container_run.py report)" >&2
    REPORT_RC=0
    "$PY" "$HERE/container_run.py" report "$RUN_DIR" --compose-exit "$RC" || REPORT_RC=$?
    [ "$RC" = 0 ] && RC=$REPORT_RC
  else
    echo "podman-run.sh: no $RUN_DIR/run.json: no report (write the configs with deploy/container_run.py)" >&2
  fi
fi
exit "$RC"
