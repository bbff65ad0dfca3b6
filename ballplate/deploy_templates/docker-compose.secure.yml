# Secured stack (issue #15): mutual TLS (per-service certificates, no passwords) and access control at the router.
#
#   ballplate secure init deploy/secure/generated --cert-dir /secure      # or: python deploy/gen_credentials.py
#   chown -R 10001 deploy/secure/generated                                # the containers' user reads its key
#   docker compose -f deploy/docker-compose.yml -f deploy/secure/docker-compose.secure.yml up ...
#
# The router's Zenoh configuration becomes the generated one (tls/ endpoint, enable_mtls, ACL derived from
# ballplate_common/keys.py: ingress and egress; deploy/secure/router.json5 is the same file, for review). Each
# service mounts the CA's certificate and only its own certificate and key, and dials tls/router:7447 (the
# router's certificate names "router"). A client without a certificate of this CA cannot open a session; an
# identity may write only its own keys and receives only the keys it consumes.
# Paths are relative to deploy/ (the first compose file's directory).
x-tls: &tls
  BALLPLATE_ZENOH_CONNECT: tls/router:7447
  BALLPLATE_ZENOH_TLS_CA: /secure/ca.pem
services:
  router:
    volumes:
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/router.json5:/etc/ballplate/router.json5:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/ca.pem:/secure/ca.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/router.pem:/secure/router.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/router.key:/secure/router.key:ro
  robot:
    environment:
      <<: *tls
      BALLPLATE_ZENOH_TLS_CERT: /secure/robot.pem
      BALLPLATE_ZENOH_TLS_KEY: /secure/robot.key
    volumes:
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/ca.pem:/secure/ca.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/robot.pem:/secure/robot.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/robot.key:/secure/robot.key:ro
  servo:
    environment:
      <<: *tls
      BALLPLATE_ZENOH_TLS_CERT: /secure/servo.pem
      BALLPLATE_ZENOH_TLS_KEY: /secure/servo.key
    volumes:
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/ca.pem:/secure/ca.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/servo.pem:/secure/servo.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/servo.key:/secure/servo.key:ro
  high-level:
    environment:
      <<: *tls
      BALLPLATE_ZENOH_TLS_CERT: /secure/high-level.pem
      BALLPLATE_ZENOH_TLS_KEY: /secure/high-level.key
    volumes:
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/ca.pem:/secure/ca.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/high-level.pem:/secure/high-level.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/high-level.key:/secure/high-level.key:ro
  recorder:
    environment:
      <<: *tls
      BALLPLATE_ZENOH_TLS_CERT: /secure/recorder.pem
      BALLPLATE_ZENOH_TLS_KEY: /secure/recorder.key
    volumes:
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/ca.pem:/secure/ca.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/recorder.pem:/secure/recorder.pem:ro
      - ${BALLPLATE_SECURE_DIR:-./secure/generated}/recorder.key:/secure/recorder.key:ro
