# Triton on CPU nodes: the models' CPU configuration (configs/cpu.pbtxt: KIND_CPU, one torch thread
# per model process). For trying the stack on a cluster without GPUs; the tiny model only.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target: {kind: Deployment, name: disk-triton}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --model-config-name=cpu
      - op: replace
        path: /spec/template/spec/containers/0/resources
        value:
          requests: {cpu: "4", memory: 4Gi}
          limits: {cpu: "4", memory: 8Gi}
