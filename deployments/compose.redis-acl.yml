# Override: Redis with ACL users instead of the password-less local demo, the way the Kubernetes
# manifests run it (deployments/k8s/redis.yaml).
#
#   export REDIS_SERVER_PASSWORD=$(openssl rand -hex 32) REDIS_AGENT_PASSWORD=$(openssl rand -hex 32)
#   docker compose -f docker-compose.yml -f deployments/compose.redis-acl.yml up --build
#
# (or put the two variables in .env). Use URL-safe passwords (hex): the agent's password travels
# inside its redis:// URL.
#
# Users:
#   default         no password, may only PING (the healthcheck); everything else is refused (NOPERM)
#   uspilot-server  the server: keys and channels under uspilot:*, every command but @dangerous
#   uspilot-agent   the robot agent: the same rights (it reads commands and writes events, telemetry,
#                   frames, heartbeats, report drafts and the e-stop latch, all under uspilot:*;
#                   signed reports go to the departments from the server)
# Both need the key prefix to stay the default `uspilot` (USPILOT_REDIS_PREFIX,
# USPILOT_AGENT_DAEMON__STREAM_PREFIX); change the ~uspilot:* patterns with it.
#
# The passwords end up in the container's command line (visible to `docker inspect` on this host).
# That is acceptable for a local demo; a shared host should mount an ACL file instead (--aclfile).

services:
  redis:
    command:
      - redis-server
      - --save
      - ""
      - --appendonly
      - "no"
      - --user
      - default
      - "on"
      - nopass
      - resetchannels
      - -@all
      - +ping
      - --user
      - uspilot-server
      - "on"
      - ">${REDIS_SERVER_PASSWORD:?set REDIS_SERVER_PASSWORD, e.g. openssl rand -hex 32}"
      - "~uspilot:*"
      - "&*"
      - +@all
      - -@dangerous
      - --user
      - uspilot-agent
      - "on"
      - ">${REDIS_AGENT_PASSWORD:?set REDIS_AGENT_PASSWORD, e.g. openssl rand -hex 32}"
      - "~uspilot:*"
      - "&*"
      - +@all
      - -@dangerous

  server:
    environment:
      # They override any user:password in USPILOT_REDIS_URL.
      USPILOT_REDIS_USERNAME: uspilot-server
      USPILOT_REDIS_PASSWORD: ${REDIS_SERVER_PASSWORD:?set REDIS_SERVER_PASSWORD}

  agent:
    environment:
      USPILOT_AGENT_DAEMON__REDIS_URL: redis://uspilot-agent:${REDIS_AGENT_PASSWORD:?set REDIS_AGENT_PASSWORD}@redis:6379/0
