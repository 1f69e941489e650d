# The trainer service (capsule.v1.Trainer): trains on CPU (one run at a time), publishes
# verified bundles into its registry and serves them (ListModels, GetModel). Datasets and the
# registry live on a persistent volume.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: capsule-trainer-data
  labels: {app.kubernetes.io/name: capsule-trainer, app.kubernetes.io/part-of: capsule}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 20Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-trainer
  labels: {app.kubernetes.io/name: capsule-trainer, app.kubernetes.io/part-of: capsule}
spec:
  replicas: 1
  # One pod owns the volume: stop the old pod before starting the new one.
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-trainer}
  template:
    metadata:
      labels: {app.kubernetes.io/name: capsule-trainer, app.kubernetes.io/part-of: capsule}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: trainer
          image: capsule:dev
          args: ["trainer"]
          env:
            - {name: CAPSULE_GRPC_ADDR, value: "0.0.0.0:50051"}
            # Plaintext on the pod network only behind a mesh that encrypts it; otherwise mount a TLS
            # secret and set CAPSULE_TLS_CERT / CAPSULE_TLS_KEY (and CAPSULE_TLS_CLIENT_CA) instead.
            - {name: CAPSULE_INSECURE, value: "true"}
            - {name: CAPSULE_METRICS_ADDR, value: "0.0.0.0:9090"}
            - {name: TRAINER_REGISTRY, value: /data/models}
            - {name: TRAINER_DATA_ROOT, value: /data}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          readinessProbe:
            grpc: {port: 50051, service: capsule.v1.Trainer}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: capsule-trainer-data}
---
apiVersion: v1
kind: Service
metadata:
  name: capsule-trainer
  labels: {app.kubernetes.io/name: capsule-trainer, app.kubernetes.io/part-of: capsule}
spec:
  selector: {app.kubernetes.io/name: capsule-trainer}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: metrics, port: 9090, targetPort: metrics}
