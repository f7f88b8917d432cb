# For clusters with KServe: the DISK models as one InferenceService. The stock Triton runtime of
# KServe lacks the disk package the python models import, so the predictor runs this project's
# Triton image (model repository inside) as a custom container, serving gRPC (h2c) on 8001:
# disk_rollout streams one response per rollout step (decoupled), which needs gRPC.
#   kubectl apply -n disk-serve -f deploy/kubernetes/kserve/inferenceservice.yaml
# KServe scales it on concurrency (requests in flight per pod: one per rollout), the same signal as
# the HPA of the Kubernetes base. The gateway (base/gateway.yaml, DISK_MODEL=epona) can sit in front of it.
# It serves Epona on the GPU configuration from the checkpoint volume of the gpu overlay (a claim on a
# volume holding the folder `disk convert-epona --out` wrote; docs/epona.md: Running Epona):
#   kubectl apply -n disk-serve -f deploy/kubernetes/overlays/gpu/epona-checkpoint.yaml
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: disk
  annotations:
    serving.kserve.io/deploymentMode: RawDeployment
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 8
    scaleMetric: concurrency
    scaleTarget: 4
    securityContext:
      runAsNonRoot: true
      runAsUser: 10001  # the image's user `disk` (docker/triton.Dockerfile)
      runAsGroup: 10001
      fsGroup: 10001
      fsGroupChangePolicy: OnRootMismatch
      seccompProfile: {type: RuntimeDefault}
    containers:
      - name: kserve-container
        image: disk-triton:0.1.0
        args:
          - tritonserver
          - --model-repository=/opt/disk/model_repository
          - --model-config-name=gpu
          - --allow-gpu-metrics=true
          - --http-port=8000
          - --grpc-port=8001
          - --metrics-port=8002
          - --exit-timeout-secs=300
        env:
          # the model configs/gpu.pbtxt's warm-up is shaped for, from the mounted checkpoint
          - {name: DISK_MODEL, value: epona}
          - {name: DISK_CHECKPOINT, value: /checkpoints/epona}
          - {name: HOME, value: /tmp}
        ports:
          - {name: h2c, containerPort: 8001, protocol: TCP}
        # Triton's health endpoints on its HTTP port (RawDeployment: the kubelet probes the pod directly)
        startupProbe:
          httpGet: {path: /v2/health/ready, port: 8000}
          periodSeconds: 10
          failureThreshold: 60
        readinessProbe:
          httpGet: {path: /v2/health/ready, port: 8000}
          periodSeconds: 5
        livenessProbe:
          httpGet: {path: /v2/health/live, port: 8000}
          periodSeconds: 10
        resources:
          requests: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
          limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
        securityContext:
          allowPrivilegeEscalation: false
          capabilities: {drop: [ALL]}
        volumeMounts:
          - {name: shm, mountPath: /dev/shm}
          - {name: checkpoint, mountPath: /checkpoints/epona, readOnly: true}
    volumes:
      - name: shm
        emptyDir: {medium: Memory, sizeLimit: 4Gi}
      - name: checkpoint
        persistentVolumeClaim: {claimName: disk-epona-checkpoint, readOnly: true}
