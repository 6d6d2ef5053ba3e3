# USPilot inference server (deployments/server.Dockerfile image), embedded model on CPU.
#
# /cache ($XDG_CACHE_HOME) is an emptyDir seeded by an init container from the copy of the model
# that the image converted at build time (PRECONVERT=1), so a pod starts in seconds and the root
# filesystem can stay read-only. For several replicas sharing one converted copy, replace the
# emptyDir with a ReadWriteMany PersistentVolumeClaim and drop the init container.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: uspilot-server
  labels:
    app.kubernetes.io/name: uspilot-server
    app.kubernetes.io/part-of: uspilot
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: uspilot-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: uspilot-server
        app.kubernetes.io/part-of: uspilot
    spec:
      # Service links would inject variables such as USPILOT_PORT=tcp://... for a Service whose name
      # maps onto the USPILOT_ prefix, and the settings would read them: keep them off.
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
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
          ports:
            - name: http
              containerPort: 8000
          # The server listens only once the model is loaded; /health then answers 200 (status
          # "degraded" while Redis is unreachable).
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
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
