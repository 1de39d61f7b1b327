# Grafana datasource provisioning: the compose Prometheus, under the fixed uid the dashboards name.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: mmbev-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090  # host networking (docker-compose.yml)
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
