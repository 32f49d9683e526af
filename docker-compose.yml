# The paper's square as containers: a Zenoh router, the SITL plant, one service per agent,
# the ground station and the recorder (writing to the `runs` volume). Every swarm process is a
# Zenoh client of the router and uses the same CLI commands as `swarm run`.
# The MAVLink link of vehicle i goes plant -> agent<i>:14540+i-1 and back to plant:14580+i-1.
# tests/test_compose.py checks every command against the project's own argument parsers, and runs
# the file for real under podman (scripts/compose_test.py, `make compose-test`) with
# docker-compose.local-router.yml standing in for the eclipse/zenoh image it cannot pull here.
x-swarm: &swarm
  build: .
  image: swarm-scaling:0.1.0
  depends_on: [router]
  restart: "no"
  # depends_on only orders the starts: the image's entry point waits until the router listens
  # (a Zenoh client started first would fail at once), then execs the command. The MAVLink ends
  # (agents, plant) also wait until their peers' names resolve (SWARM_WAIT_RESOLVE: UDP into a
  # name not up yet goes nowhere).
  environment:
    SWARM_WAIT_FOR: "router:7447"

services:
  router:
    image: eclipse/zenoh:1.10.2
    # A string, not a list: podman-compose 1.0.3 appends an override's list to this one instead
    # of replacing it (docker-compose.local-router.yml replaces it).
    command: "-l tcp/0.0.0.0:7447 --no-multicast-scouting"
    ports: ["7447:7447"]

  recorder:
    <<: *swarm
    command: ["python", "-m", "swarm", "record", "--fleet", "demo", "--out", "/runs/run.mcap",
              "--scenario", "scenarios/paper_square.toml",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-scouting"]
    volumes: ["runs:/runs"]

  plant:
    <<: *swarm
    # After the agents: it resolves agent<i> when it starts (and at 1 Hz), so their containers
    # should already have names on the network.
    depends_on: [router, agent1, agent2, agent3, agent4]
    environment: {SWARM_WAIT_FOR: "router:7447", SWARM_WAIT_RESOLVE: "agent1,agent2,agent3,agent4"}
    command: ["python", "-m", "sitl_plant", "--vehicles", "4", "--fleet", "demo",
              "--scenario", "scenarios/paper_square.toml", "--gcs-port", "0",
              "--host", "agent{id}",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-scouting"]

  agent1:
    <<: *swarm
    environment: {SWARM_WAIT_FOR: "router:7447", SWARM_WAIT_RESOLVE: "plant"}
    command: ["python", "-m", "agent_proc", "--fleet", "demo", "--id", "1", "--mavlink-out", "plant:14580",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-scouting"]
  agent2:
    <<: *swarm
    environment: {SWARM_WAIT_FOR: "router:7447", SWARM_WAIT_RESOLVE: "plant"}
    command: ["python", "-m", "agent_proc", "--fleet", "demo", "--id", "2", "--mavlink-out", "plant:14581",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-scouting"]
  agent3:
    <<: *swarm
    environment: {SWARM_WAIT_FOR: "router:7447", SWARM_WAIT_RESOLVE: "plant"}
    command: ["python", "-m", "agent_proc", "--fleet", "demo", "--id", "3", "--mavlink-out", "plant:14582",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-scouting"]
  agent4:
    <<: *swarm
    environment: {SWARM_WAIT_FOR: "router:7447", SWARM_WAIT_RESOLVE: "plant"}
    command: ["python", "-m", "agent_proc", "--fleet", "demo", "--id", "4", "--mavlink-out", "plant:14583",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-scouting"]

  ground:
    <<: *swarm
    depends_on: [router, recorder, plant, agent1, agent2, agent3, agent4]
    command: ["python", "-m", "ground_station", "run", "scenarios/paper_square.toml",
              "--fleet", "demo", "--duration", "20", "--wait-agents", "60",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-scouting"]

volumes:
  runs: {}
