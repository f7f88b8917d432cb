# promtool test rules docker/prometheus-rules.test.yml: each alert of prometheus-rules.yml firing on
# the series that should raise it, and staying silent on healthy ones (its runbook_url among its
# annotations: tests/ops/test_prometheus_rules.py checks that each names a section of docs/runbooks.md).
rule_files: [prometheus-rules.yml]
evaluation_interval: 1m

tests:
  # the trajectory branch skips 70% of its steps (healthy), the vision branch 10% (collapsed), summed
  # over the step policies of the traffic (policy disk's and uniform's; disk's and none's, which skips none)
  - interval: 1m
    input_series:
      - series: 'disk_diffusion_steps_total{job="triton", instance="t:8002", branch="trajectory", decision="skipped", policy="disk"}'
        values: '0+6x40'
      - series: 'disk_diffusion_steps_total{job="triton", instance="t:8002", branch="trajectory", decision="computed", policy="disk"}'
        values: '0+2x40'
      - series: 'disk_diffusion_steps_total{job="triton", instance="t:8002", branch="trajectory", decision="skipped", policy="uniform"}'
        values: '0+1x40'
      - series: 'disk_diffusion_steps_total{job="triton", instance="t:8002", branch="trajectory", decision="computed", policy="uniform"}'
        values: '0+1x40'
      - series: 'disk_diffusion_steps_total{job="triton", instance="t:8002", branch="vision", decision="skipped", policy="disk"}'
        values: '0+1x40'
      - series: 'disk_diffusion_steps_total{job="triton", instance="t:8002", branch="vision", decision="computed", policy="disk"}'
        values: '0+4x40'
      - series: 'disk_diffusion_steps_total{job="triton", instance="t:8002", branch="vision", decision="skipped", policy="none"}'
        values: '0x40'
      - series: 'disk_diffusion_steps_total{job="triton", instance="t:8002", branch="vision", decision="computed", policy="none"}'
        values: '0+5x40'
    promql_expr_test:
      - expr: round(disk:skip_ratio:rate5m, 0.0001)
        eval_time: 20m
        exp_samples:
          - labels: '{branch="trajectory"}'
            value: 0.7
          - labels: '{branch="vision"}'
            value: 0.1
    alert_rule_test:
      - alertname: DiskSkipRatioCollapsed
        eval_time: 10m  # below 20% for 5 minutes only: still pending
        exp_alerts: []
      - alertname: DiskSkipRatioCollapsed
        eval_time: 20m
        exp_alerts:
          - exp_labels: {severity: warning, branch: vision}
            exp_annotations:
              runbook_url: "docs/runbooks.md#diskskipratiocollapsed"
              summary: "DISK skips only 10% of the vision steps"
              description: "The vision branch has skipped under 20% of its diffusion steps for 10 minutes: rollouts cost nearly the full K network evaluations. Either the traffic asks for policy none, or the skip test refuses (a new checkpoint, changed thresholds)."

  # no traffic: the ratio is undefined (0 / 0), no alert
  - interval: 1m
    input_series:
      - series: 'disk_diffusion_steps_total{branch="vision", decision="skipped"}'
        values: '0x40'
      - series: 'disk_diffusion_steps_total{branch="vision", decision="computed"}'
        values: '0x40'
    alert_rule_test:
      - alertname: DiskSkipRatioCollapsed
        eval_time: 30m
        exp_alerts: []

  # 95 finished streams a minute, 5 internal errors and 50 invalid requests: 5 / 150 = 3.3%, no alert;
  # then 30 backend failures a minute on top (rollouts that had streamed, so already among the 95):
  # 35 / 150 = 23%, the alert fires 5 minutes later
  - interval: 1m
    input_series:
      - series: 'disk_gateway_request_duration_seconds_count{job="gateway", instance="g:8080"}'
        values: '0+95x40'
      - series: 'disk_gateway_errors_total{job="gateway", instance="g:8080", kind="internal"}'
        values: '0+5x40'
      - series: 'disk_gateway_errors_total{job="gateway", instance="g:8080", kind="invalid"}'
        values: '0+50x40'
      - series: 'disk_gateway_errors_total{job="gateway", instance="g:8080", kind="backend"}'
        values: '0x15 0+30x25'
    promql_expr_test:
      - expr: round(disk_gateway:error_ratio:rate5m, 0.0001)
        eval_time: 14m
        exp_samples:
          - labels: '{}'
            value: 0.0333
    alert_rule_test:
      - alertname: DiskGatewayErrorRatioHigh
        eval_time: 14m
        exp_alerts: []
      - alertname: DiskGatewayErrorRatioHigh
        eval_time: 30m
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              runbook_url: "docs/runbooks.md#diskgatewayerrorratiohigh"
              summary: "23.33% of the rollout requests fail on the server side"
              description: "Over 5% of the gateway's rollout requests ended in internal, unavailable, sessions, backend or midway errors for 5 minutes (disk_gateway_errors_total by kind on the dashboard)."

  # first frames within 1 s (healthy), then all of them between 10 and 30 s
  - interval: 1m
    input_series:
      - series: 'disk_gateway_time_to_first_frame_seconds_bucket{instance="g:8080", le="1"}'
        values: '0+10x15 150x25'
      - series: 'disk_gateway_time_to_first_frame_seconds_bucket{instance="g:8080", le="10"}'
        values: '0+10x15 150x25'
      - series: 'disk_gateway_time_to_first_frame_seconds_bucket{instance="g:8080", le="30"}'
        values: '0+10x40'
      - series: 'disk_gateway_time_to_first_frame_seconds_bucket{instance="g:8080", le="+Inf"}'
        values: '0+10x40'
    promql_expr_test:
      - expr: round(disk_gateway:time_to_first_frame_seconds:p95_5m, 0.0001)
        eval_time: 10m
        exp_samples:
          - labels: '{}'
            value: 0.95
    alert_rule_test:
      - alertname: DiskTimeToFirstFrameSlow
        eval_time: 10m
        exp_alerts: []
      - alertname: DiskTimeToFirstFrameSlow
        eval_time: 35m
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              runbook_url: "docs/runbooks.md#disktimetofirstframeslow"
              summary: "Time to first frame p95 is 29s"
              description: "The 95th percentile of the time from a rollout request to its first frame has been over 10 s for 5 minutes: Triton's queues (pending requests) or too few instances."

  # gateway a: both of its Triton servers down; gateway b: one of two up
  - interval: 1m
    input_series:
      - series: 'disk_gateway_backend_up{job="gateway", instance="a:8080", server="t1:8001"}'
        values: '1x5 0x10'
      - series: 'disk_gateway_backend_up{job="gateway", instance="a:8080", server="t2:8001"}'
        values: '0x15'
      - series: 'disk_gateway_backend_up{job="gateway", instance="b:8080", server="t1:8001"}'
        values: '0x15'
      - series: 'disk_gateway_backend_up{job="gateway", instance="b:8080", server="t2:8001"}'
        values: '1x15'
    alert_rule_test:
      - alertname: DiskNoTritonUp
        eval_time: 5m
        exp_alerts: []
      - alertname: DiskNoTritonUp
        eval_time: 8m
        exp_alerts:
          - exp_labels: {severity: critical, job: gateway, instance: "a:8080"}
            exp_annotations:
              runbook_url: "docs/runbooks.md#disknotritonup"
              summary: "Gateway a:8080 has no Triton server up"
              description: "None of the Triton servers of gateway a:8080 passes its health probe (disk_gateway_backend_up): its rollout requests are answered 503."

  # 98 finished streams a minute and 2 requests refused busy (429): 2 / 100 = 2%, no alert; then 25
  # refused a minute from minute 15: 25 / 123 = 20%, the alert fires 5 minutes later
  - interval: 1m
    input_series:
      - series: 'disk_gateway_request_duration_seconds_count{job="gateway", instance="g:8080"}'
        values: '0+98x40'
      - series: 'disk_gateway_errors_total{job="gateway", instance="g:8080", kind="busy"}'
        values: '0+2x15 55+25x24'
      - series: 'disk_gateway_errors_total{job="gateway", instance="g:8080", kind="internal"}'
        values: '0x40'
    promql_expr_test:
      - expr: round(disk_gateway:busy_ratio:rate5m, 0.0001)
        eval_time: 14m
        exp_samples:
          - labels: '{}'
            value: 0.02
      - expr: round(disk_gateway:busy_ratio:rate5m, 0.0001)
        eval_time: 30m
        exp_samples:
          - labels: '{}'
            value: 0.2033
    alert_rule_test:
      - alertname: DiskGatewaySaturated
        eval_time: 14m
        exp_alerts: []
      - alertname: DiskGatewaySaturated
        eval_time: 18m  # over 5% since minute 16: still pending
        exp_alerts: []
      - alertname: DiskGatewaySaturated
        eval_time: 30m
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              runbook_url: "docs/runbooks.md#diskgatewaysaturated"
              summary: "20.33% of the rollout requests are refused busy (429)"
              description: "Over 5% of the gateway's rollout requests have been answered 429 busy for 5 minutes: the gateways hold DISK_MAX_CONCURRENCY rollouts each, and clients are told to retry later. Add gateway replicas or raise DISK_MAX_CONCURRENCY, within what the Triton servers carry."
