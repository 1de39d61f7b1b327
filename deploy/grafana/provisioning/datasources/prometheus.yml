# Grafana datasource provisioning: the compose Prometheus, under the fixed uid the dashboards name.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: mmbev-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
