# Helm values for prometheus-community/prometheus-adapter: serves trajgen_queue_rows per pod on
# the custom metrics API (custom.metrics.k8s.io), which the HPA (base/hpa.yaml) reads.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/monitoring/prometheus-adapter-values.yaml
# Prometheus must scrape the pods (they carry prometheus.io/scrape annotations; with the
# Prometheus Operator use a PodMonitor on port "http", path /metrics) and keep the
# `namespace` and `pod` labels.
prometheus:
  url: http://prometheus-server.monitoring.svc
  port: 80
rules:
  default: false
  custom:
    # Queue depth in goal rows, smoothed over 1 minute (the gauge moves by whole requests).
    - seriesQuery: 'trajgen_queue_rows{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^trajgen_queue_rows$"
        as: "trajgen_queue_rows"
      metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
    # Alternative target: p99 queue wait in seconds (histogram trajgen_queue_seconds); point the
    # HPA at trajgen_queue_seconds_p99 with e.g. averageValue "50m" (50 ms) instead.
    - seriesQuery: 'trajgen_queue_seconds_bucket{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^trajgen_queue_seconds_bucket$"
        as: "trajgen_queue_seconds_p99"
      metricsQuery: 'histogram_quantile(0.99, sum(rate(<<.Series>>{<<.LabelMatchers>>}[2m])) by (le, <<.GroupBy>>))'
