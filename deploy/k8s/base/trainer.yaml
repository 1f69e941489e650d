# The trainer service (capsule.v1.Trainer): trains on CPU (one run at a time), publishes
# verified bundles into its registry and serves them (ListModels, GetModel). Datasets and the
# registry live on a persistent volume.
#
# Sizing: BENCHMARKS.md ("Training and accuracy") measured training on 2 cores (one thread per
# run, RAYON_NUM_THREADS=1, beside other work): the fusion variant 22 minutes, the DVO variant
# 3 minutes, features about 5 minutes. Idle, this container used at most 3.0 MiB
# (deploy/README.md, "Measured here"); its memory while training was not measured: request 1Gi
# and limit 4Gi are a guess to check on the first real run.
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
  revisionHistoryLimit: 3
  # One pod owns the volume: stop the old pod before starting the new one.
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-trainer}
  template:
    metadata:
      labels: {app.kubernetes.io/name: capsule-trainer, app.kubernetes.io/part-of: capsule}
    spec:
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: trainer
          image: capsule
          args: ["trainer"]
          env:
            - {name: CAPSULE_GRPC_ADDR, value: "0.0.0.0:50051"}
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
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            privileged: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: capsule-trainer-data}
        - name: tmp
          emptyDir: {sizeLimit: 1Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: capsule-trainer
  labels: {app.kubernetes.io/name: capsule-trainer, app.kubernetes.io/part-of: capsule}
spec:
  selector: {app.kubernetes.io/name: capsule-trainer}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9090, targetPort: metrics}
