# USPilot inference server (deployments/server.Dockerfile image), embedded model on CPU.
#
# Replicas: hpa.yaml scales this Deployment between 2 and 6 on CPU, so `replicas` is left out here
# (an apply would otherwise reset the autoscaler's choice); pdb.yaml keeps one serving during node
# drains. Replicas share nothing but Redis: plans, sessions and events live there, so /execute and
# /sessions/{id}/events may land on any replica.
#
# Probes:
#   startupProbe   /health, up to 10 minutes (embedded model: seconds; an 8B hf checkpoint: minutes)
#   readinessProbe /ready: 200 only while the model is loaded and Redis answers, else 503 and the pod
#                  leaves the Service endpoints
#   livenessProbe  /health: the process answers; a Redis outage does not restart the pods
#
# /cache ($XDG_CACHE_HOME) is an emptyDir seeded by an init container from the copy of the model
# that the image converted at build time (PRECONVERT=1), so a pod starts in seconds and the root
# filesystem can stay read-only. For replicas sharing one converted copy, replace the emptyDir with a
# ReadWriteMany PersistentVolumeClaim and drop the init container.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: uspilot-server
  labels:
    app.kubernetes.io/name: uspilot-server
    app.kubernetes.io/part-of: uspilot
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: uspilot-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: uspilot-server
        app.kubernetes.io/part-of: uspilot
    spec:
      # Service links would inject variables such as USPILOT_PORT=tcp://... for a Service whose name
      # maps onto the USPILOT_ prefix, and the settings would read them: keep them off.
      enableServiceLinks: false
      automountServiceAccountToken: false
      # Server-sent event streams end within USPILOT_EXECUTION__SSE_MAX_S anyway; clients reconnect.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # Spread replicas over nodes so one node going away leaves the others serving.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: uspilot-server
      initContainers:
        - name: seed-model-cache
          image: uspilot-server:local
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c", "cp -a /cache/. /seed/ && ls -la /seed"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              cpu: 500m
              memory: 256Mi
          volumeMounts:
            - name: cache
              mountPath: /seed
      containers:
        - name: server
          image: uspilot-server:local
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef:
                name: uspilot-server-config
          env:
            # Bearer-token hashes (JSON list of {name, role, sha256}); secret.yaml.
            - name: USPILOT_AUTH__TOKENS
              valueFrom:
                secretKeyRef: {name: uspilot-auth, key: tokens}
            # The server's Redis ACL user; they override any user:password in USPILOT_REDIS_URL.
            - name: USPILOT_REDIS_USERNAME
              valueFrom:
                secretKeyRef: {name: uspilot-redis, key: server-username}
            - name: USPILOT_REDIS_PASSWORD
              valueFrom:
                secretKeyRef: {name: uspilot-redis, key: server-password}
          ports:
            - name: http
              containerPort: 8000
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 120
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          # The HPA's CPU utilisation is measured against the request.
          resources:
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "4"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: cache
              mountPath: /cache
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: cache
          emptyDir:
            sizeLimit: 2Gi
        - name: tmp
          emptyDir:
            sizeLimit: 512Mi
---
apiVersion: v1
kind: Service
metadata:
  name: uspilot-server
  labels:
    app.kubernetes.io/name: uspilot-server
    app.kubernetes.io/part-of: uspilot
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: uspilot-server
  ports:
    - name: http
      port: 8000
      targetPort: http
