# The preprocessing service (capsule.v1.Preprocess): decoding, vessel enhancement, keyframes,
# Farneback flow and, for the default model `ekf-vo`, the classical VO. CPU-bound.
#
# Sizing, from BENCHMARKS.md (2-core AMD EPYC KVM guest, 2026-12-17):
# - "Preprocess service": one frame per stream at a time on the service's CPU pool, so one
#   stream keeps at most one core busy.
# - "The classical VO in the served default": one 30 fps `ekf-vo` session keeps 0.87 cores busy
#   for the whole chain (preprocess + magloc + fusion in one process), most of it here (the VO
#   adds 11-12 ms of CPU a frame); `magnetic-kalman` sessions 0.51 cores each. The chain's
#   resident memory grew from 97 MiB (1 session) to 121 / 173 / 216 MiB (2 / 3 / 4), about
#   20 MiB a session for the VO's pyramids.
# - deploy/README.md ("Measured here", the container smoke test, 2026-12-17): this container
#   alone, one 30 fps `ekf-vo` stream, used 64-73 % of a core on average (at most 91 %) and at
#   most 33 MiB.
# So a pod takes 2 streams (PREPROCESS_MAX_STREAMS) and requests 2 x 0.87 cores; its CPU pool
# (PREPROCESS_CPU_JOBS=2) never runs more than 2 frames at once, so the limit is 2 cores.
# Memory: request 128Mi (twice the one-stream peak, plus the VO's ~20 MiB a stream); limit
# 512Mi (headroom for queued 640x480 frames under backpressure, not a measurement).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-preprocess
  labels: {app.kubernetes.io/name: capsule-preprocess, app.kubernetes.io/part-of: capsule}
spec:
  # No `replicas`: the HorizontalPodAutoscaler (hpa.yaml) owns the count.
  revisionHistoryLimit: 3
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-preprocess}
  template:
    metadata:
      labels: {app.kubernetes.io/name: capsule-preprocess, app.kubernetes.io/part-of: capsule}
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
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: capsule-preprocess}
      containers:
        - name: preprocess
          image: capsule
          args: ["preprocess"]
          env:
            - {name: CAPSULE_GRPC_ADDR, value: "0.0.0.0:50051"}
            - {name: CAPSULE_METRICS_ADDR, value: "0.0.0.0:9090"}
            - {name: CAPSULE_SHUTDOWN_GRACE_MS, value: "20000"}
            - {name: PREPROCESS_MAX_STREAMS, value: "2"}
            - {name: PREPROCESS_CPU_JOBS, value: "2"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          # Kubernetes' own gRPC health checks (grpc.health.v1, Kubernetes 1.27+), plaintext:
          # readiness asks for this service, liveness for the server as a whole. The prod
          # overlay replaces them (TLS, see deploy/README.md).
          readinessProbe:
            grpc: {port: 50051, service: capsule.v1.Preprocess}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: 1750m, memory: 128Mi}
            limits: {cpu: "2", memory: 512Mi}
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
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 64Mi}
---
# Headless (no cluster IP): the name resolves to the ready pods' addresses, one per replica.
# Fusion resolves it (FUSION_PREPROCESS_ADDR=dns:///capsule-preprocess:50051, again every
# FUSION_DOWNSTREAM_RESOLVE_MS), keeps a connection to each pod and puts each new session on the
# pod with the fewest; a ClusterIP would balance connections, not streams, and put all of one
# fusion replica's sessions on one pod. A pod that is not ready drops out of the answer.
apiVersion: v1
kind: Service
metadata:
  name: capsule-preprocess
  labels: {app.kubernetes.io/name: capsule-preprocess, app.kubernetes.io/part-of: capsule}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: capsule-preprocess}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9090, targetPort: metrics}
