# A Prometheus scrape job for the pods that ask for it (prometheus.io/scrape, /port, /path
# annotations, as the Triton and gateway pods do), labelled with their namespace and pod: the labels
# the prometheus-adapter rules map onto Kubernetes objects. Merge into your prometheus.yml, with the
# recording and alerting rules of docker/prometheus-rules.yml in its rule_files (they name no job).
scrape_configs:
  - job_name: disk-serve-pods
    kubernetes_sd_configs:
      - role: pod
        namespaces: {names: [disk-serve]}
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
        action: keep
        regex: "true"
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_path]
        action: replace
        target_label: __metrics_path__
        regex: (.+)
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        action: replace
        regex: ([^:]+)(?::\d+)?;(\d+)
        replacement: $1:$2
        target_label: __address__
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
        target_label: app
