# The robot agent for robot-1 (deployments/agent.Dockerfile image): the daemon on the simulated MuJoCo
# cell. With real hardware the agent runs on the robot PC next to the arm, not in the cluster; this
# Deployment is the simulated cell, and the same settings apply on the PC.
#
# Exactly one agent per robot id: replicas 1 and strategy Recreate, so a rollout stops the old pod
# before it starts the new one and two agents never drive one robot (the consumer group would share
# its commands between them). Do not put an HPA on this Deployment.
#
# Adding robot-2: copy this file and change the robot id everywhere (names, labels, the env var), then
# list the copy in kustomization.yaml:
#
#   sed 's/robot-1/robot-2/g' agent-robot-1.yaml > agent-robot-2.yaml
#   # resources: [..., agent-robot-1.yaml, agent-robot-2.yaml]
#
# (tests/deploy/ checks every agent-*.yaml: listed, replicas 1, Recreate, an id matching its name.)
# Each robot has its own streams (uspilot:<robot-id>:*), so agents never see each other's commands.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: uspilot-agent-robot-1
  labels:
    app.kubernetes.io/name: uspilot-agent
    app.kubernetes.io/instance: robot-1
    app.kubernetes.io/part-of: uspilot
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: uspilot-agent
      app.kubernetes.io/instance: robot-1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: uspilot-agent
        app.kubernetes.io/instance: robot-1
        app.kubernetes.io/part-of: uspilot
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      # SIGTERM makes the daemon stop a running step safely (probe lifted off) and record the rest of
      # the plan as interrupted before it exits.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: agent
          image: uspilot-agent:local
          imagePullPolicy: IfNotPresent
          env:
            # Which robot this agent drives: its command, control and event streams are named after it.
            - name: USPILOT_AGENT_DAEMON__ROBOT_ID
              value: robot-1
            # The agent's Redis ACL user (uspilot-redis Secret). Defined before the URL that uses them:
            # Kubernetes expands $(VAR) only from variables listed earlier.
            - name: REDIS_USERNAME
              valueFrom:
                secretKeyRef: {name: uspilot-redis, key: agent-username}
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef: {name: uspilot-redis, key: agent-password}
            - name: USPILOT_AGENT_DAEMON__REDIS_URL
              value: redis://$(REDIS_USERNAME):$(REDIS_PASSWORD)@redis:6379/0
            - name: MPLCONFIGDIR
              value: /tmp/matplotlib
          # Alive while the daemon's heartbeat thread beats: the newest heartbeat entry is under 10 s
          # old by Redis's own clock. Startup allows the cell to be built and the first beat sent. During
          # a Redis outage the probe fails too and the pod restarts after a minute; the daemon has by
          # then stopped the arm safely (probe lifted off), and the restart reconnects the same way.
          startupProbe:
            exec:
              command:
                - python
                - -c
                - >-
                  import os, sys, redis;
                  e = os.environ.get;
                  r = redis.Redis.from_url(e('USPILOT_AGENT_DAEMON__REDIS_URL', 'redis://127.0.0.1:6379/0'), socket_connect_timeout=3, socket_timeout=3);
                  last = r.xrevrange(e('USPILOT_AGENT_DAEMON__STREAM_PREFIX', 'uspilot') + ':' + e('USPILOT_AGENT_DAEMON__ROBOT_ID', 'robot-1') + ':heartbeat', count=1);
                  s, us = r.time();
                  sys.exit(0 if last and s * 1000 + us // 1000 - int(last[0][0].split(b'-')[0]) < 10000 else 1)
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 36
          livenessProbe:
            exec:
              command:
                - python
                - -c
                - >-
                  import os, sys, redis;
                  e = os.environ.get;
                  r = redis.Redis.from_url(e('USPILOT_AGENT_DAEMON__REDIS_URL', 'redis://127.0.0.1:6379/0'), socket_connect_timeout=3, socket_timeout=3);
                  last = r.xrevrange(e('USPILOT_AGENT_DAEMON__STREAM_PREFIX', 'uspilot') + ':' + e('USPILOT_AGENT_DAEMON__ROBOT_ID', 'robot-1') + ':heartbeat', count=1);
                  s, us = r.time();
                  sys.exit(0 if last and s * 1000 + us // 1000 - int(last[0][0].split(b'-')[0]) < 10000 else 1)
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # Reports' key frames and saved images (XDG_DATA_HOME); use a PersistentVolumeClaim to keep them.
            - name: data
              mountPath: /data
            - name: cache
              mountPath: /cache
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          emptyDir:
            sizeLimit: 2Gi
        - name: cache
          emptyDir:
            sizeLimit: 512Mi
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
