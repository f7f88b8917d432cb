apiVersion: 1
providers:
  - name: disk
    folder: DISK-Serve
    type: file
    options:
      path: /var/lib/grafana/dashboards
