# Triton on GPU nodes: one GPU per Triton pod (one server per GPU, all four models on it), the
# models' GPU configuration (configs/gpu.pbtxt: KIND_GPU, bf16, Epona's shapes in its warm-up), GPU
# metrics, up to 8 pods. Triton serves Epona (DISK_MODEL=epona) from the checkpoint on the volume of
# epona-checkpoint.yaml, mounted read-only at /checkpoints/epona (DISK_CHECKPOINT); the gateways name
# the same model, whose frame size they check client contexts against.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: disk-serve
resources:
  - ../../base
  - epona-checkpoint.yaml
labels:
  - pairs: {app.kubernetes.io/part-of: disk-serve}
    includeTemplates: true
patches:
  - target: {kind: Deployment, name: disk-triton}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --model-config-name=gpu
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --allow-gpu-metrics=true
      - op: replace
        path: /spec/template/spec/containers/0/resources
        value:
          requests: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
          limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
      - op: add
        path: /spec/template/spec/tolerations
        value:
          - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      - op: replace
        path: /spec/template/spec/volumes/0/emptyDir/sizeLimit
        value: 4Gi
  # Epona from the checkpoint volume (env and mounts merged by name)
  - target: {kind: Deployment, name: disk-triton}
    patch: |-
      apiVersion: apps/v1
      kind: Deployment
      metadata: {name: disk-triton}
      spec:
        template:
          spec:
            containers:
              - name: triton
                env:
                  - {name: DISK_MODEL, value: epona}
                  - {name: DISK_CHECKPOINT, value: /checkpoints/epona}
                volumeMounts:
                  - {name: checkpoint, mountPath: /checkpoints/epona, readOnly: true}
            volumes:
              - name: checkpoint
                persistentVolumeClaim: {claimName: disk-epona-checkpoint, readOnly: true}
  - target: {kind: Deployment, name: disk-gateway}
    patch: |-
      apiVersion: apps/v1
      kind: Deployment
      metadata: {name: disk-gateway}
      spec:
        template:
          spec:
            containers:
              - name: gateway
                env:
                  - {name: DISK_MODEL, value: epona}
  - target: {kind: HorizontalPodAutoscaler, name: disk-triton}
    patch: |-
      - op: replace
        path: /spec/maxReplicas
        value: 8
