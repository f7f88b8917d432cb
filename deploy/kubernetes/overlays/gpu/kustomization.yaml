# Triton on GPU nodes: one GPU per Triton pod (one server per GPU, all four models on it), the
# models' GPU configuration (configs/gpu.pbtxt: KIND_GPU, bf16), GPU metrics, up to 8 pods.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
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
  - target: {kind: HorizontalPodAutoscaler, name: disk-triton}
    patch: |-
      - op: replace
        path: /spec/maxReplicas
        value: 8
