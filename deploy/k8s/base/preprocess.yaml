# The preprocessing service (capsule.v1.Preprocess): vessel enhancement, keyframes, Farneback
# flow. CPU-bound: about one core per active camera stream at 30 fps.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-preprocess
  labels: {app.kubernetes.io/name: capsule-preprocess, app.kubernetes.io/part-of: capsule}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-preprocess}
  template:
    metadata:
      labels: {app.kubernetes.io/name: capsule-preprocess, app.kubernetes.io/part-of: capsule}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001}
      containers:
        - name: preprocess
          image: capsule:dev
          args: ["preprocess"]
          env:
            - {name: CAPSULE_GRPC_ADDR, value: "0.0.0.0:50051"}
            # Plaintext on the pod network only behind a mesh that encrypts it; otherwise mount a TLS
            # secret and set CAPSULE_TLS_CERT / CAPSULE_TLS_KEY (and CAPSULE_TLS_CLIENT_CA) instead.
            - {name: CAPSULE_INSECURE, value: "true"}
            - {name: CAPSULE_METRICS_ADDR, value: "0.0.0.0:9090"}
            - {name: CAPSULE_SHUTDOWN_GRACE_MS, value: "20000"}
            - {name: PREPROCESS_MAX_STREAMS, value: "4"}
            - {name: PREPROCESS_CPU_JOBS, value: "2"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          readinessProbe:
            grpc: {port: 50051, service: capsule.v1.Preprocess}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: "2", memory: 512Mi}
            limits: {memory: 1Gi}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
---
# Fusion keeps one HTTP/2 connection per downstream service, so all of one fusion replica's
# streams land on one pod behind this ClusterIP: scale with fusion, or add a gRPC-aware mesh.
apiVersion: v1
kind: Service
metadata:
  name: capsule-preprocess
  labels: {app.kubernetes.io/name: capsule-preprocess, app.kubernetes.io/part-of: capsule}
spec:
  selector: {app.kubernetes.io/name: capsule-preprocess}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: metrics, port: 9090, targetPort: metrics}
