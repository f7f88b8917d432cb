# The HTTP gateway (docker/gateway.Dockerfile, `disk serve`) on the Triton backend.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: disk-gateway
  labels: {app.kubernetes.io/name: disk-gateway, app.kubernetes.io/component: gateway}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: disk-gateway}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: disk-gateway, app.kubernetes.io/component: gateway}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's user `disk`
        runAsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: disk-gateway}
      containers:
        - name: gateway
          image: disk-gateway
          args: [disk, serve]
          env:
            - {name: DISK_BACKEND, value: triton}
            # every Triton pod behind the headless Service (re-resolved as pods come and go)
            - {name: DISK_TRITON_DNS, value: "disk-triton:8001"}
            # sessions shared by every gateway replica
            - {name: DISK_SESSION_URL, value: "redis://disk-redis:6379/0"}
            - {name: DISK_MODEL, value: tiny}  # the model Triton runs: the gateway checks client frames against it
            - {name: DISK_HOST, value: 0.0.0.0}
            - {name: DISK_PORT, value: "8080"}
            - {name: DISK_MAX_CONCURRENCY, value: "32"}
            - {name: MPLCONFIGDIR, value: /tmp/matplotlib}
            - {name: HOME, value: /tmp}  # the root file system is read-only: caches go to the emptyDir
          envFrom:
            - secretRef: {name: disk-gateway-api-keys}  # DISK_API_KEYS, digests only
          ports:
            - {name: http, containerPort: 8080, protocol: TCP}
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 60
          # ready while at least one Triton server is (503 otherwise); Redis being down fails only
          # the requests with a session, so it does not make the gateway unready
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: 500m, memory: 768Mi}
            limits: {cpu: "2", memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: disk-gateway
  labels: {app.kubernetes.io/name: disk-gateway}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: disk-gateway}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: disk-gateway
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: disk-gateway}
