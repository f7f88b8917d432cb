global:
  scrape_interval: 5s
  evaluation_interval: 5s
# the recording and alerting rules (mounted beside this file; docs/operations.md)
rule_files: [prometheus-rules.yml]
scrape_configs:
  - job_name: triton
    static_configs: [{targets: ["triton:8002"]}]
  - job_name: gateway
    static_configs: [{targets: ["gateway:8080"]}]
