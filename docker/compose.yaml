# The drarl service with docker compose: the official zenoh router, one ingest (store owner),
# two reasoners, two trainers. Every container reads the same services/ configs (mounted read-only).
#
#   services/tls/make-certs.sh /etc/drarl/tls drarl.example.org      # once, see services/README.md
#   drarl fleet add vehicle-0001 vehicle-0002                         # the vehicles (users.txt, fleet.json)
#   drarl fleet render --zenoh-config services/zenoh/router.json5 -o /etc/drarl/router.json5
#   docker compose -f docker/compose.yaml up -d --build
#   docker compose -f docker/compose.yaml logs -f ingest
#
# Secrets stay on the host, outside the repository: ${DRARL_ETC} (default /etc/drarl) holds
# users.txt (the router's user:password dictionary), credentials.env (DRARL_ZENOH_USER /
# DRARL_ZENOH_PASSWORD of the `service` user), tls/ (router.key, router.crt, ca.crt), fleet.json
# (the vehicles) and router.json5 (services/zenoh/router.json5 with one ACL entry per vehicle
# merged in, made by `drarl fleet render`: zenohd cannot merge the fleet itself).
name: drarl

x-drarl: &drarl
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: drarl:local
  # DRARL_ZENOH_USER / DRARL_ZENOH_PASSWORD: never in this file or in the image.
  env_file:
    - ${DRARL_ETC:-/etc/drarl}/credentials.env
  depends_on:
    - router
  # drarl serve exits 2 when the router is not reachable yet: restart until it is.
  restart: unless-stopped
  stop_signal: SIGTERM
  read_only: true
  tmpfs:
    - /tmp
  security_opt:
    - no-new-privileges:true
  cap_drop:
    - ALL

services:
  router:
    image: eclipse/zenoh:1.10.2
    # a tiny init as PID 1 forwards docker stop's SIGTERM to zenohd and reaps its children
    init: true
    # zenohd with the production router config: TLS 7448, usrpwd, access control. It is the
    # RENDERED file (`drarl fleet render`, see the top): services/zenoh/router.json5 plus each
    # vehicle's ACL entries, so a vehicle may upload only under its own id. Render it before the
    # first `up` (a missing file would be mounted as an empty folder and zenohd would not start),
    # and again after every `drarl fleet add|remove`, then `docker compose restart router`.
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ${DRARL_ETC:-/etc/drarl}/router.json5:/etc/zenoh/router.json5:ro
      - ${DRARL_ETC:-/etc/drarl}/users.txt:/etc/drarl/users.txt:ro
      - ${DRARL_ETC:-/etc/drarl}/tls:/etc/drarl/tls:ro
    ports:
      # Only TLS leaves the host; plain TCP 7447 stays on the compose network (ingest, reasoners).
      - "7448:7448"
    restart: unless-stopped
    security_opt:
      - no-new-privileges:true

  ingest:
    <<: *drarl
    command: ["serve", "--config", "services/drarl.toml", "--role", "ingest"]
    volumes:
      - ../services:/opt/drarl/services:ro
      # The case store: exactly one ingest container owns it.
      - drarl-data:/var/lib/drarl
    # SIGTERM: finish the uploads in flight, close SQLite.
    stop_grace_period: 30s

  reasoner:
    <<: *drarl
    command: ["serve", "--config", "services/drarl.toml", "--role", "reasoner"]
    volumes:
      - ../services:/opt/drarl/services:ro
    deploy:
      # Workers scale freely: the store hands each case to one of them.
      replicas: 2
    # SIGTERM: finish the case in hand, hand it in.
    stop_grace_period: 60s

  trainer:
    <<: *drarl
    command: ["serve", "--config", "services/drarl.toml", "--role", "trainer", "--trainer-dir", "/var/lib/drarl-trainer"]
    # the trainer credential (drarl-trainer: the job queue only), not the service's
    env_file:
      - ${DRARL_ETC:-/etc/drarl}/trainer.env
    volumes:
      - ../services:/opt/drarl/services:ro
      # The job folders of each trainer (scratch: the checkpoints live in the store).
      - /var/lib/drarl-trainer
    deploy:
      # One job per trainer at a time; the store hands each job to one of them, and a job whose
      # trainer dies resumes on the other from its last checkpoint.
      replicas: 2
    # SIGTERM: the job goes back to the queue with its last checkpoint.
    stop_grace_period: 60s

volumes:
  drarl-data:
