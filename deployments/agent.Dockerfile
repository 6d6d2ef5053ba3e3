# syntax=docker/dockerfile:1
#
# USPilot robot agent: the robot PC's daemon on the simulated MuJoCo cell (no torch, no language model).
#
#   docker build -f deployments/agent.Dockerfile -t uspilot-agent:local .
#   docker run --rm -e USPILOT_AGENT_DAEMON__REDIS_URL=redis://host.docker.internal:6379/0 uspilot-agent:local
#
# Runtime configuration: environment variables with prefix USPILOT_AGENT_ and nested delimiter __
# (robot_agent/settings.py), e.g. USPILOT_AGENT_DAEMON__REDIS_URL, USPILOT_AGENT_DAEMON__ROBOT_ID,
# USPILOT_AGENT_ADMITTANCE__DEFAULT_SETPOINT_N. Rendering is headless through Mesa's EGL (software).

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    USPILOT_GRAPHS_DIR=/app/graphs \
    XDG_CACHE_HOME=/cache \
    XDG_DATA_HOME=/data

# Mesa's EGL and OpenGL for offscreen rendering on the CPU (MuJoCo's camera).
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app

# 1. The robot PC's dependencies only (the same specs as pyproject.toml, without torch and the models).
COPY deployments/agent-requirements.txt deployments/agent-requirements.txt
# constraints.txt: the versions the test suite passed with (the SBOM's), so the image matches what was tested.
COPY constraints.txt constraints.txt
RUN pip install --no-cache-dir -c constraints.txt -r deployments/agent-requirements.txt

# 2. The project itself without its declared dependencies: the server's (torch, transformers) stay out.
COPY pyproject.toml README.md ./
COPY shared/ shared/
COPY server/ server/
COPY robot_agent/ robot_agent/
COPY graphs/ graphs/
RUN pip install --no-cache-dir --no-deps .

RUN groupadd --system --gid 10001 uspilot \
    && useradd --system --uid 10001 --gid uspilot --create-home --home-dir /home/uspilot uspilot \
    && mkdir -p /cache /data \
    && chown uspilot:uspilot /cache /data

USER 10001:10001
VOLUME /data

# The daemon's heartbeat is on Redis (uspilot:<robot>:heartbeat); the container is healthy while it
# can import its stack and reach Redis.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, redis; redis.Redis.from_url(os.environ.get('USPILOT_AGENT_DAEMON__REDIS_URL', 'redis://127.0.0.1:6379/0'), socket_connect_timeout=3).ping()"]

CMD ["uspilot", "agent"]
