# The fusion service (capsule.v1.Fusion): the clients' entry point. Serves the model bundles
# baked into the image (/models); records sessions that ask for it under /data/recordings.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-fusion
  labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-fusion}
  template:
    metadata:
      labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: fusion
          image: capsule:dev
          args: ["fusion"]
          env:
            - {name: CAPSULE_GRPC_ADDR, value: "0.0.0.0:50051"}
            # Plaintext on the pod network only behind a mesh that encrypts it; otherwise mount a TLS
            # secret and set CAPSULE_TLS_CERT / CAPSULE_TLS_KEY (and CAPSULE_TLS_CLIENT_CA) instead.
            - {name: CAPSULE_INSECURE, value: "true"}
            - {name: CAPSULE_METRICS_ADDR, value: "0.0.0.0:9090"}
            - {name: CAPSULE_SHUTDOWN_GRACE_MS, value: "20000"}
            - {name: FUSION_PREPROCESS_ADDR, value: "http://capsule-preprocess:50051"}
            - {name: FUSION_MAGLOC_ADDR, value: "http://capsule-magloc:50051"}
            - {name: FUSION_MODELS_DIR, value: /models}
            - {name: FUSION_DATA_DIR, value: /data/recordings}
            - {name: FUSION_MAX_SESSIONS, value: "8"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          readinessProbe:
            grpc: {port: 50051, service: capsule.v1.Fusion}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {memory: 1Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
      volumes:
        # Recordings live as long as the pod; use a PersistentVolumeClaim to keep them.
        - name: data
          emptyDir: {sizeLimit: 10Gi}
---
# A session is one long gRPC stream: put an L7 (HTTP/2-aware) load balancer or a mesh in front
# of this Service so new streams spread over the replicas.
apiVersion: v1
kind: Service
metadata:
  name: capsule-fusion
  labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
spec:
  selector: {app.kubernetes.io/name: capsule-fusion}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: metrics, port: 9090, targetPort: metrics}
