# The magnetic localization service (capsule.v1.MagneticLocalizer): 5-DoF dipole fits at the
# Hall array's rate, about 50 us each, so one small pod serves many sessions.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-magloc
  labels: {app.kubernetes.io/name: capsule-magloc, app.kubernetes.io/part-of: capsule}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-magloc}
  template:
    metadata:
      labels: {app.kubernetes.io/name: capsule-magloc, app.kubernetes.io/part-of: capsule}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001}
      containers:
        - name: magloc
          image: capsule:dev
          args: ["magloc"]
          env:
            - {name: CAPSULE_GRPC_ADDR, value: "0.0.0.0:50051"}
            # Plaintext on the pod network only behind a mesh that encrypts it; otherwise mount a TLS
            # secret and set CAPSULE_TLS_CERT / CAPSULE_TLS_KEY (and CAPSULE_TLS_CLIENT_CA) instead.
            - {name: CAPSULE_INSECURE, value: "true"}
            - {name: CAPSULE_METRICS_ADDR, value: "0.0.0.0:9090"}
            - {name: CAPSULE_SHUTDOWN_GRACE_MS, value: "20000"}
            - {name: MAGLOC_MAX_STREAMS, value: "64"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          readinessProbe:
            grpc: {port: 50051, service: capsule.v1.MagneticLocalizer}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: 250m, memory: 128Mi}
            limits: {memory: 256Mi}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
---
apiVersion: v1
kind: Service
metadata:
  name: capsule-magloc
  labels: {app.kubernetes.io/name: capsule-magloc, app.kubernetes.io/part-of: capsule}
spec:
  selector: {app.kubernetes.io/name: capsule-magloc}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: metrics, port: 9090, targetPort: metrics}
