# A router, the correction service and the simulator (in place of the RTC) on one host:
#   LOWFC_API_TOKEN=$(python3 -c "import secrets; print(secrets.token_urlsafe(32))") \
#     docker compose -f deploy/compose.yaml up --build
# Dashboard: http://localhost:8000/ ; RTC, recorders and remote dashboards connect to tcp/<host>:7447.
services:
  router:
    build: {context: .., dockerfile: deploy/Containerfile}
    image: lowfc
    command: ["router", "--config", "/etc/lowfc/router.json5"]
    ports: ["7447:7447"]
    restart: unless-stopped
  serve:
    image: lowfc
    depends_on: [router]
    env_file: [lowfc.env]
    environment:
      LOWFC_ZENOH_CONNECT: tcp/router:7447
      LOWFC_ZENOH_LISTEN: ""
      LOWFC_MODELS_DIR: /opt/lowfc/models
      LOWFC_STATE_FILE: /var/lib/lowfc/state.json
      LOWFC_API_HOST: 0.0.0.0
      LOWFC_API_TOKEN: ${LOWFC_API_TOKEN:?set LOWFC_API_TOKEN}
    volumes: ["lowfc-state:/var/lib/lowfc"]
    ports: ["8000:8000"]
    restart: on-failure
  sim:
    image: lowfc
    depends_on: [serve]
    command: ["sim", "--preset", "keck-nirc2-lp-vortex", "--instrument", "nirc2", "--connect", "tcp/router:7447",
              "--rate", "20", "--drift", "0.01"]
    restart: on-failure
volumes:
  lowfc-state: {}
