# Values for the prometheus-community/prometheus-adapter chart: the custom metrics that the Triton
# HPA (base/autoscaling.yaml) reads.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter -n monitoring \
#     -f deploy/kubernetes/prometheus-adapter/values.yaml
# The series need `namespace` and `pod` labels: prometheus-scrape.yaml is a scrape job that sets
# them from the pods' prometheus.io/* annotations.
prometheus:
  url: http://prometheus.monitoring.svc
  port: 9090
rules:
  default: false
  custom:
    # rollouts in flight on each Triton pod (the gauge of disk_rollout): what the HPA targets
    - seriesQuery: 'disk_active_rollouts{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^disk_active_rollouts$"
        as: "disk_active_rollouts"
      metricsQuery: 'sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
    # the alternative Triton's own chart scales on: time a network request waits in the queues of
    # the pod's models, per request over the last minute (microseconds)
    - seriesQuery: 'nv_inference_queue_duration_us{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^nv_inference_queue_duration_us$"
        as: "disk_queue_us_per_request"
      metricsQuery: >-
        sum(rate(nv_inference_queue_duration_us{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)
        / clamp_min(sum(rate(nv_inference_request_success{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>), 1e-9)
