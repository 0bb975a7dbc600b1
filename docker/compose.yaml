# replica next to its robots: the replica server, a Zenoh router, and two optional profiles:
#   ros2  zenoh-bridge-ros2dds, carrying the UR driver's ROS 2 topics (host network, for DDS)
#   sim   `replica robot-sim`, MuJoCo twins of the arms standing in for a real cell
# See docs/docker.md.
#
#   export REPLICA_API_TOKEN="$(openssl rand -hex 24)"
#   docker compose -f docker/compose.yaml up -d --build          # replica + router
#   docker compose -f docker/compose.yaml --profile sim up -d    # ... + simulated arms
#   docker compose -f docker/compose.yaml --profile ros2 up -d   # ... + the ROS 2 bridge
#
# Variables (shell or docker/.env): REPLICA_API_TOKEN (required), CELL_NAMESPACE (the bridge's
# ROS namespace, empty by default), ROS_DOMAIN_ID (0), ROS_DISTRO (jazzy; humble for a Humble
# robot PC), ZENOH_VERSION (the router and bridge image tag), ZENOH_BIND (127.0.0.1). The operator UI
# is at /ui/ on the REST port, behind a login; Viser's own port is not published.
name: replica

x-replica-image: &replica-image
  image: replica:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  replica:
    <<: *replica-image
    init: true
    restart: unless-stopped
    environment:
      REPLICA_API_TOKEN: ${REPLICA_API_TOKEN:?set REPLICA_API_TOKEN to a secret of 16+ characters}
      REPLICA_BACKEND: zenoh
      REPLICA_ZENOH__MODE: client
      REPLICA_ZENOH__CONNECT: '["tcp/zenoh-router:7447"]'
      REPLICA_ZENOH__NAMESPACE_PREFIX: ${CELL_NAMESPACE:-}
    ports:
      - "8000:8000"  # REST API, stream and the UI at /ui/ (login); Viser stays on loopback
    volumes:
      - replica-data:/data
    depends_on:
      - zenoh-router
    stop_grace_period: 20s

  zenoh-router:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    restart: unless-stopped
    command:
      - --listen
      - tcp/0.0.0.0:7447
      - --no-multicast-scouting
      - --rest-http-port
      - none
    ports:
      # For the bridge on the host network (profile ros2) or on the robot PC.
      - "${ZENOH_BIND:-127.0.0.1}:7447:7447"

  zenoh-bridge-ros2dds:
    profiles: [ros2]
    image: eclipse/zenoh-bridge-ros2dds:${ZENOH_VERSION:-1.10.2}
    restart: unless-stopped
    # DDS discovery is multicast on the robot's network: the bridge must be on the host's.
    network_mode: host
    environment:
      ROS_DOMAIN_ID: ${ROS_DOMAIN_ID:-0}
      # The robot PC's ROS 2 distribution: ros_discovery_info carries 16-byte gids from Iron on
      # and 24-byte ones before (humble); a wrong value leaves every topic unrouted.
      ROS_DISTRO: ${ROS_DISTRO:-jazzy}
    # The same config file and flags as the interop suite (scripts/interop.sh), which runs it
    # through this plugin version against a DDS driver (docs/real-arm.md).
    volumes:
      - ./zenoh-bridge-ros2dds.json5:/etc/zenoh-bridge-ros2dds.json5:ro
    command:
      - --config
      - /etc/zenoh-bridge-ros2dds.json5
      - --mode
      - client
      - --connect
      - tcp/127.0.0.1:7447
      - --no-multicast-scouting
      - --namespace
      - /${CELL_NAMESPACE:-}
    depends_on:
      - zenoh-router

  robot-sim:
    <<: *replica-image
    profiles: [sim]
    init: true
    restart: unless-stopped
    command:
      - replica
      - robot-sim
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/zenoh-router:7447
      - --namespace-prefix
      - ${CELL_NAMESPACE:-}
      - --robots
      - left_arm,right_arm
    healthcheck:
      disable: true  # the image's check probes replica serve's /healthz
    depends_on:
      - zenoh-router

volumes:
  replica-data:
