global:
  scrape_interval: 5s
scrape_configs:
  - job_name: triton
    static_configs: [{targets: ["triton:8002"]}]
  - job_name: gateway
    static_configs: [{targets: ["gateway:8080"]}]
