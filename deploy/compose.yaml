# A router, the correction service and the simulator (in place of the RTC) on one host:
#   LOWFC_API_TOKEN=$(python3 -c "import secrets; print(secrets.token_urlsafe(32))") \
#     docker compose -f deploy/compose.yaml up --build
# The router requires a login (deploy/README.md, "Who may publish what"): first install the Zenoh
# files on the docker host in ${LOWFC_ZENOH_DIR:-/etc/lowfc/zenoh} (router.json5, users.txt and
# the three role files with their passwords), owned by uid 10001 (the image's lowfc user), mode
# 0600; every service mounts that folder read-only at /etc/lowfc/zenoh.
# Dashboard: http://127.0.0.1:8000/ (the host's loopback: put the site's reverse proxy in front to
# go further); RTC, recorders and remote dashboards connect to tcp/<host>:7447 with their login.
x-zenoh-files: &zenoh-files "${LOWFC_ZENOH_DIR:-/etc/lowfc/zenoh}:/etc/lowfc/zenoh:ro"
services:
  router:
    build: {context: .., dockerfile: deploy/Containerfile}
    image: lowfc
    command: ["router", "--config", "/etc/lowfc/zenoh/router.json5"]
    volumes: [*zenoh-files]
    ports: ["7447:7447"]
    restart: unless-stopped
  serve:
    image: lowfc
    depends_on: [router]
    env_file: [lowfc.env]
    environment:
      LOWFC_ZENOH_CONNECT: tcp/router:7447
      LOWFC_ZENOH_LISTEN: ""
      LOWFC_ZENOH_CONFIG: /etc/lowfc/zenoh/daemon.json5  # logs in as lowfc-daemon
      LOWFC_MODELS_DIR: /opt/lowfc/models
      LOWFC_STATE_FILE: /var/lib/lowfc/state.json
      LOWFC_CACHE_DIR: /var/lib/lowfc/cache  # the TD model's ONNX graph, exported from its weights on first load
      LOWFC_API_HOST: 0.0.0.0  # inside the container; published on the host's loopback only (ports)
      LOWFC_API_TOKEN: ${LOWFC_API_TOKEN:?set LOWFC_API_TOKEN}
    volumes: ["lowfc-state:/var/lib/lowfc", *zenoh-files]
    ports: ["127.0.0.1:8000:8000"]
    restart: on-failure
  sim:
    image: lowfc
    depends_on: [serve]
    volumes: [*zenoh-files]
    # it logs in as lowfc-rtc, the camera's role (deploy/README.md, "Who may publish what")
    command: ["sim", "--preset", "keck-nirc2-lp-vortex", "--instrument", "nirc2", "--connect", "tcp/router:7447",
              "--zenoh-config", "/etc/lowfc/zenoh/rtc.json5", "--rate", "20", "--drift", "0.01"]
    restart: on-failure
volumes:
  lowfc-state: {}
