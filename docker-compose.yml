# The `demo` SITL (2 UAVs, 60 s) as one container per service, with the same entry points and port plan
# as `cotrack sitl demo` (cotrack/service.py): base port B = 14600 on 127.0.0.1, gcs radio port B,
# vehicle N at B + N, monitor B + 99, the gcs's telemetry forward to 127.0.0.1:14550 (where
# QGroundControl and `mavproxy.py --master udpin:127.0.0.1:14550` listen).
#
# The runners bind and connect one address (--host, loopback by default), so the containers share the
# host's network stack (network_mode: host, Linux) instead of a bridge network with peer host names.
#
#   docker compose up --build        # run the mission; summary.json and figures land in the cotrack-out volume
#   docker compose run --rm monitor  # live view of the running mission (or `cotrack monitor` on the host)
name: cotrack

x-service: &service
  build: .
  image: cotrack:latest
  network_mode: host
  init: true
  restart: "no"

services:
  sim_bridge:
    <<: *service
    command: ["python", "-m", "sim_bridge", "demo", "--base-port", "14600", "--speedup", "1"]

  gcs:
    <<: *service
    command: ["python", "-m", "gcs", "demo", "--base-port", "14600", "--speedup", "1",
              "--forward", "127.0.0.1:14550", "--out", "/home/cotrack/out/demo-sitl"]
    volumes:
      - cotrack-out:/home/cotrack/out

  uav_agent_1:
    <<: *service
    command: ["python", "-m", "uav_agent", "demo", "--id", "1", "--base-port", "14600", "--speedup", "1"]

  uav_agent_2:
    <<: *service
    command: ["python", "-m", "uav_agent", "demo", "--id", "2", "--base-port", "14600", "--speedup", "1"]

  # Not started by `up`: `docker compose run --rm monitor`.
  monitor:
    <<: *service
    profiles: ["monitor"]
    tty: true
    command: ["python", "-m", "gcs.monitor", "--connect", "127.0.0.1:14699"]

volumes:
  cotrack-out:
