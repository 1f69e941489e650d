# JSON patch for every Deployment. The kubelet's gRPC probe connects in plaintext (the TLS
# mode of Kubernetes 1.37 skips verification but sends no client certificate, which preprocess
# and magloc require), so with TLS on :50051 the probes become: readiness = the gRPC port
# accepts connections, liveness = the metrics server (plaintext HTTP on :9090) answers.
# Weaker than the gRPC health checks: readiness no longer follows NOT_SERVING (fusion's
# downstream checks, the drain at shutdown). See deploy/README.md.
- op: replace
  path: /spec/template/spec/containers/0/readinessProbe
  value:
    tcpSocket: {port: 50051}
    periodSeconds: 5
- op: replace
  path: /spec/template/spec/containers/0/livenessProbe
  value:
    httpGet: {path: /metrics, port: 9090}
    initialDelaySeconds: 5
    periodSeconds: 10
