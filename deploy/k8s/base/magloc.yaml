# The magnetic localization service (capsule.v1.MagneticLocalizer): 5-DoF dipole fits of the
# Hall array's samples.
#
# Sizing: BENCHMARKS.md ("Magloc service", 2026-12-12): server-side fit p50 53-55 us, and with
# the simulator's 2 uT noise (re-initialisations included) a mean of 0.117 ms a sample, at most
# 0.3-0.5 ms, so the fits of one 100 Hz stream take about 1 % of a core (at worst 5 %). With
# the gRPC work around them, this container used 5 % of a core (at most 6 %) for one 100 Hz
# stream and at most 3.9 MiB (deploy/README.md, "Measured here"). A pod takes 16 streams
# (MAGLOC_MAX_STREAMS: about 0.8 core at that rate), requests 500m (10 streams) and is limited
# to 1 core; memory request 32Mi, limit 256Mi (headroom, not a measurement).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-magloc
  labels: {app.kubernetes.io/name: capsule-magloc, app.kubernetes.io/part-of: capsule}
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-magloc}
  template:
    metadata:
      labels: {app.kubernetes.io/name: capsule-magloc, app.kubernetes.io/part-of: capsule}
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
            matchLabels: {app.kubernetes.io/name: capsule-magloc}
      containers:
        - name: magloc
          image: capsule
          args: ["magloc"]
          env:
            - {name: CAPSULE_GRPC_ADDR, value: "0.0.0.0:50051"}
            - {name: CAPSULE_METRICS_ADDR, value: "0.0.0.0:9090"}
            - {name: CAPSULE_SHUTDOWN_GRACE_MS, value: "20000"}
            - {name: MAGLOC_MAX_STREAMS, value: "16"}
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
            requests: {cpu: 500m, memory: 32Mi}
            limits: {cpu: "1", memory: 256Mi}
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
# Headless, as capsule-preprocess (see there): fusion resolves dns:///capsule-magloc:50051 to the
# ready pods and spreads its sessions' Track streams over them.
apiVersion: v1
kind: Service
metadata:
  name: capsule-magloc
  labels: {app.kubernetes.io/name: capsule-magloc, app.kubernetes.io/part-of: capsule}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: capsule-magloc}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9090, targetPort: metrics}
