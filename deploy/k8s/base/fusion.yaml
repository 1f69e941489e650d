# The fusion service (capsule.v1.Fusion): the clients' entry point. Serves the model bundles
# baked into the image (/models); records sessions that ask for it under /data/recordings.
#
# Sizing, from BENCHMARKS.md (2-core AMD EPYC KVM guest, 2026-12-17): the whole chain in one
# process (fusion + preprocess + magloc + the load generator's clients) sustained 3 to 6 30 fps
# sessions of the fusion network on 2 cores, depending on the host ("Load test", "Overload"),
# 1 of the default `ekf-vo` ("The classical VO in the served default"); at 3 admitted sessions
# and 6 refused it stayed at 108 MiB resident ("Overload: three times the sustainable
# sessions"). Fusion's own share is small beside preprocessing: this container alone used
# 4-5 % of a core (at most 6 %) and at most 33 MiB for one 30 fps `ekf-vo` session
# (deploy/README.md, "Measured here"). A pod admits 8 sessions (FUSION_MAX_SESSIONS, the
# service's default): request 500m (8 x 5 %, plus the fusion network's step, "server: model"
# p50 3.4 ms a keyframe, for sessions that ask for it) and 128Mi; limit 2 cores and 1Gi
# (headroom for recording queues, not a measurement).
#
# Sessions survive a fusion pod (issue 20, item 4): every replica writes a snapshot of each of
# its sessions at each keyframe into FUSION_RESUME_DIR, a volume all replicas share; a client
# whose pod died reconnects with its resume token (the `capsule-resume-token` response
# metadata) and continues on any replica. That needs a ReadWriteMany volume (NFS, CephFS,
# EFS, Filestore, Azure Files...): set `storageClassName` for your cluster's RWX class. One
# snapshot is about 40 KB and is removed when its session ends cleanly or after
# FUSION_RESUME_TTL_S (1 h), so 1 GiB holds far more sessions than the replicas admit.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: capsule-fusion-resume
  labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 1Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-fusion
  labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
spec:
  # No `replicas`: the HorizontalPodAutoscaler (hpa.yaml) owns the count.
  revisionHistoryLimit: 3
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-fusion}
  template:
    metadata:
      labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
    spec:
      # A session is one long stream that dies with its pod (issue 20, item 4): the grace period
      # lets running sessions finish (CAPSULE_SHUTDOWN_GRACE_MS) before the kill.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: capsule-fusion}
      containers:
        - name: fusion
          image: capsule
          args: ["fusion"]
          env:
            - {name: CAPSULE_GRPC_ADDR, value: "0.0.0.0:50051"}
            - {name: CAPSULE_METRICS_ADDR, value: "0.0.0.0:9090"}
            - {name: CAPSULE_SHUTDOWN_GRACE_MS, value: "20000"}
            # Headless Services: every ready pod a replica, resolved again every 5 s; each
            # session goes to the replica with the fewest and moves on if it dies.
            - {name: FUSION_PREPROCESS_ADDR, value: "dns:///capsule-preprocess:50051"}
            - {name: FUSION_MAGLOC_ADDR, value: "dns:///capsule-magloc:50051"}
            - {name: FUSION_DOWNSTREAM_RESOLVE_MS, value: "5000"}
            - {name: FUSION_MODELS_DIR, value: /models}
            - {name: FUSION_DATA_DIR, value: /data/recordings}
            - {name: FUSION_MAX_SESSIONS, value: "8"}
            - {name: FUSION_RESUME_DIR, value: /resume}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          # Readiness follows fusion's own health, which is NOT_SERVING while preprocess or
          # magloc does not answer SERVING (FUSION_DOWNSTREAM_HEALTH_MS).
          readinessProbe:
            grpc: {port: 50051, service: capsule.v1.Fusion}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: 500m, memory: 128Mi}
            limits: {cpu: "2", memory: 1Gi}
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
            - {name: resume, mountPath: /resume}
            - {name: tmp, mountPath: /tmp}
      volumes:
        # Recordings live as long as the pod; use a PersistentVolumeClaim to keep them.
        - name: data
          emptyDir: {sizeLimit: 10Gi}
        # Shared by every fusion replica (see the PersistentVolumeClaim above).
        - name: resume
          persistentVolumeClaim: {claimName: capsule-fusion-resume}
        - name: tmp
          emptyDir: {sizeLimit: 64Mi}
---
# A session is one long gRPC stream and a Service balances connections: put an HTTP/2-aware
# load balancer or a mesh in front of this Service so new sessions spread over the replicas.
apiVersion: v1
kind: Service
metadata:
  name: capsule-fusion
  labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
spec:
  selector: {app.kubernetes.io/name: capsule-fusion}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9090, targetPort: metrics}
