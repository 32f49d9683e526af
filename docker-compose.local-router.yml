# Override for machines that cannot pull the eclipse/zenoh image (here: only the package mirrors
# are reachable, no container registry). It is a stand-in for that image, not a fake of the
# system under test: the router service runs the project's own `swarm router` (a Zenoh session
# in router mode from the same eclipse-zenoh 1.10 the fleet uses) in the project's image, on the
# same endpoint, without scouting. Every other service is exactly docker-compose.yml's.
#
#   podman-compose -f docker-compose.yml -f docker-compose.local-router.yml up
#
# Docker users with registry access need no override: `docker compose up`.
services:
  router:
    build: .
    image: swarm-scaling:0.1.0
    # A string like docker-compose.yml's, so that podman-compose 1.0.3 replaces it (lists it appends).
    command: "python -m swarm router --listen tcp/0.0.0.0:7447 --no-scouting"
