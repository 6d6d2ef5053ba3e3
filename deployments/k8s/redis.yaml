# Redis for the server <-> robot-agent streams. Nothing is persisted (--save "" --appendonly no):
# the streams carry live traffic, and a restart starts them empty.
#
# ACL users from the uspilot-redis Secret (secret.yaml), created from the command line at start:
#   default          no password, may only PING (the probes below); anything else is NOPERM
#   server user      keys and channels under uspilot:*, every command but @dangerous (no FLUSHALL,
#                    KEYS, CONFIG, DEBUG, SHUTDOWN, ...)
#   agent user       the same rights: commands, events, telemetry, frames, heartbeats, report drafts and the
#                    e-stop latch all live under uspilot:*
# The ~uspilot:* patterns follow the default key prefix (USPILOT_REDIS_PREFIX,
# USPILOT_AGENT_DAEMON__STREAM_PREFIX); change them together. Kubernetes expands $(VAR) in args from
# the container's env, so the Secret is the one place the passwords are written.
#
# Managed Redis instead (AWS ElastiCache / MemoryDB, Azure Cache for Redis, Google Memorystore, Redis
# Cloud): remove redis.yaml from kustomization.yaml, create the ACL users there, and set
# USPILOT_REDIS_URL in configmap.yaml to its TLS endpoint (rediss://HOST:PORT/0), the server's
# user/password in the uspilot-redis Secret, and the agents' URL host (agent-robot-1.yaml). It must be
# Redis >= 6.2 (ACLs, Streams, XAUTOCLAIM) with a single primary endpoint. Cluster mode is not
# expected to work and was not tried: one robot's keys carry no hash tag, so the agent's multi-key
# Lua script and transactions would span hash slots (CROSSSLOT).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: redis
  labels:
    app.kubernetes.io/name: redis
    app.kubernetes.io/part-of: uspilot
spec:
  replicas: 1
  # One Redis at a time: a second one would hold a different, empty set of streams.
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: redis
        app.kubernetes.io/part-of: uspilot
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 1000
        fsGroup: 1000
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7-alpine
          env:
            - name: REDIS_SERVER_USERNAME
              valueFrom:
                secretKeyRef: {name: uspilot-redis, key: server-username}
            - name: REDIS_SERVER_PASSWORD
              valueFrom:
                secretKeyRef: {name: uspilot-redis, key: server-password}
            - name: REDIS_AGENT_USERNAME
              valueFrom:
                secretKeyRef: {name: uspilot-redis, key: agent-username}
            - name: REDIS_AGENT_PASSWORD
              valueFrom:
                secretKeyRef: {name: uspilot-redis, key: agent-password}
          args:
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
            - $(REDIS_SERVER_USERNAME)
            - "on"
            - ">$(REDIS_SERVER_PASSWORD)"
            - "~uspilot:*"
            - "&*"
            - +@all
            - -@dangerous
            - --user
            - $(REDIS_AGENT_USERNAME)
            - "on"
            - ">$(REDIS_AGENT_PASSWORD)"
            - "~uspilot:*"
            - "&*"
            - +@all
            - -@dangerous
          ports:
            - name: redis
              containerPort: 6379
          # PING as the default user: allowed without a password, and all it may do.
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            initialDelaySeconds: 2
            periodSeconds: 5
          livenessProbe:
            exec:
              command: ["redis-cli", "ping"]
            initialDelaySeconds: 10
            periodSeconds: 10
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          emptyDir:
            sizeLimit: 256Mi
---
apiVersion: v1
kind: Service
metadata:
  name: redis
  labels:
    app.kubernetes.io/name: redis
    app.kubernetes.io/part-of: uspilot
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
