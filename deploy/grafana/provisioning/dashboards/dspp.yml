apiVersion: 1
providers:
  - name: dspp
    folder: DSPP
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
