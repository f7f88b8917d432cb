# DISK-Serve recording and alerting rules (docker/prometheus.yml loads them; on Kubernetes, add this
# file to your Prometheus' rule_files beside deploy/kubernetes/prometheus-adapter/prometheus-scrape.yaml).
# They use no job names, so they hold for either scrape configuration. Unit tests:
# promtool test rules docker/prometheus-rules.test.yml (tests/ops/test_prometheus_rules.py runs it).
# Every alert's runbook_url names its section of docs/runbooks.md (what it means, first checks, fixes).
groups:
  - name: disk-serve.recording
    rules:
      # the skipped share of the diffusion steps per branch (Triton's orchestrator counts them)
      - record: disk:skip_ratio:rate5m
        expr: |
          sum by (branch) (rate(disk_diffusion_steps_total{decision="skipped"}[5m]))
            / sum by (branch) (rate(disk_diffusion_steps_total[5m]))
      # server-side failures (internal 500, unavailable 503, sessions 503, backend 502, a stream broken
      # off midway) per rollout request. The requests: the finished ones (request_duration_seconds)
      # plus the ones answered before a stream started (client mistakes and busy 429 count as
      # requests, not as failures); a non-streamed rollout that fails midway counts in both, so the
      # ratio errs low by at most its own share
      - record: disk_gateway:error_ratio:rate5m
        expr: |
          sum(rate(disk_gateway_errors_total{kind=~"internal|unavailable|sessions|backend|midway"}[5m]))
            / (
              sum(rate(disk_gateway_request_duration_seconds_count[5m]))
              + sum(rate(disk_gateway_errors_total{kind=~"unauthorized|too_large|invalid|busy|unavailable|sessions|internal"}[5m]))
            )
      # rollout requests refused busy (429: the gateway's DISK_MAX_CONCURRENCY rollouts already in
      # flight) per rollout request, the requests counted as for the error ratio above
      - record: disk_gateway:busy_ratio:rate5m
        expr: |
          sum(rate(disk_gateway_errors_total{kind="busy"}[5m]))
            / (
              sum(rate(disk_gateway_request_duration_seconds_count[5m]))
              + sum(rate(disk_gateway_errors_total{kind=~"unauthorized|too_large|invalid|busy|unavailable|sessions|internal"}[5m]))
            )
      - record: disk_gateway:time_to_first_frame_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (le) (rate(disk_gateway_time_to_first_frame_seconds_bucket[5m])))
      # Triton servers that pass a gateway's health probe, per gateway
      - record: disk_gateway:backends_up:max
        expr: max without (server) (disk_gateway_backend_up)

  - name: disk-serve.alerts
    rules:
      - alert: DiskSkipRatioCollapsed
        # DISK's default settings skip about 70% of the steps on the tiny model (BENCHMARKS.md)
        expr: disk:skip_ratio:rate5m < 0.2
        for: 10m
        labels: {severity: warning}
        annotations:
          runbook_url: "docs/runbooks.md#diskskipratiocollapsed"
          summary: "DISK skips only {{ $value | humanizePercentage }} of the {{ $labels.branch }} steps"
          description: >-
            The {{ $labels.branch }} branch has skipped under 20% of its diffusion steps for 10 minutes:
            rollouts cost nearly the full K network evaluations. Either the traffic asks for policy none,
            or the skip test refuses (a new checkpoint, changed thresholds).
      - alert: DiskGatewayErrorRatioHigh
        expr: disk_gateway:error_ratio:rate5m > 0.05
        for: 5m
        labels: {severity: critical}
        annotations:
          runbook_url: "docs/runbooks.md#diskgatewayerrorratiohigh"
          summary: "{{ $value | humanizePercentage }} of the rollout requests fail on the server side"
          description: >-
            Over 5% of the gateway's rollout requests ended in internal, unavailable, sessions,
            backend or midway errors for 5 minutes (disk_gateway_errors_total by kind on the dashboard).
      - alert: DiskTimeToFirstFrameSlow
        expr: disk_gateway:time_to_first_frame_seconds:p95_5m > 10
        for: 5m
        labels: {severity: warning}
        annotations:
          runbook_url: "docs/runbooks.md#disktimetofirstframeslow"
          summary: "Time to first frame p95 is {{ $value | humanizeDuration }}"
          description: >-
            The 95th percentile of the time from a rollout request to its first frame has been over 10 s
            for 5 minutes: Triton's queues (pending requests) or too few instances.
      - alert: DiskNoTritonUp
        expr: disk_gateway:backends_up:max == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          runbook_url: "docs/runbooks.md#disknotritonup"
          summary: "Gateway {{ $labels.instance }} has no Triton server up"
          description: >-
            None of the Triton servers of gateway {{ $labels.instance }} passes its health probe
            (disk_gateway_backend_up): its rollout requests are answered 503.
      - alert: DiskGatewaySaturated
        expr: disk_gateway:busy_ratio:rate5m > 0.05
        for: 5m
        labels: {severity: warning}
        annotations:
          runbook_url: "docs/runbooks.md#diskgatewaysaturated"
          summary: "{{ $value | humanizePercentage }} of the rollout requests are refused busy (429)"
          description: >-
            Over 5% of the gateway's rollout requests have been answered 429 busy for 5 minutes: the
            gateways hold DISK_MAX_CONCURRENCY rollouts each, and clients are told to retry later.
            Add gateway replicas or raise DISK_MAX_CONCURRENCY, within what the Triton servers carry.
