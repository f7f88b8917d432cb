# Redis for the gateways' sessions: a convenience store (responses carry the summaries, clients may
# pass them back), so nothing is persisted; bounded memory, and only keys with a TTL are evicted.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: disk-redis
  labels: {app.kubernetes.io/name: disk-redis, app.kubernetes.io/component: sessions}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: disk-redis}
  strategy: {type: Recreate}
  template:
    metadata:
      labels: {app.kubernetes.io/name: disk-redis, app.kubernetes.io/component: sessions}
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999  # the image's user `redis`
        runAsGroup: 999
        fsGroup: 999
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: redis
          image: redis:7.2.5-alpine
          args: [redis-server, --save, "", --appendonly, "no", --maxmemory, 192mb, --maxmemory-policy, volatile-lru]
          ports:
            - {name: redis, containerPort: 6379, protocol: TCP}
          startupProbe:
            exec: {command: [redis-cli, ping]}
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            exec: {command: [redis-cli, ping]}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: redis}
            periodSeconds: 10
          resources:
            requests: {cpu: 100m, memory: 128Mi}
            limits: {cpu: "1", memory: 256Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          emptyDir: {sizeLimit: 64Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: disk-redis
  labels: {app.kubernetes.io/name: disk-redis}
spec:
  selector: {app.kubernetes.io/name: disk-redis}
  ports:
    - {name: redis, port: 6379, targetPort: redis, protocol: TCP}
