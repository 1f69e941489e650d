# Development: plaintext gRPC inside the cluster (CAPSULE_INSECURE; only on a network nobody
# else shares, or behind a mesh that encrypts pod traffic), no tokens, one replica of each.
#   kubectl apply -k deploy/k8s/overlays/dev
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: capsule-dev
resources:
  - namespace.yaml
  - ../../base
images:
  - name: capsule
    newName: capsule
    newTag: dev
patches:
  # Every service serves plaintext on the pod network.
  - target: {kind: Deployment, labelSelector: app.kubernetes.io/part-of=capsule}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value: {name: CAPSULE_INSECURE, value: "true"}
  # Plaintext HTTP/2 on the gRPC port, for meshes and gateways that read appProtocol.
  - target: {kind: Service, labelSelector: app.kubernetes.io/part-of=capsule}
    patch: |-
      - op: add
        path: /spec/ports/0/appProtocol
        value: kubernetes.io/h2c
  # One pod each; the autoscalers may add a second.
  - target: {kind: HorizontalPodAutoscaler, labelSelector: app.kubernetes.io/part-of=capsule}
    patch: |-
      - op: replace
        path: /spec/minReplicas
        value: 1
      - op: replace
        path: /spec/maxReplicas
        value: 2
  - target: {kind: Deployment, name: capsule-magloc}
    patch: |-
      - op: replace
        path: /spec/replicas
        value: 1
  # No ReadWriteMany storage class on a development cluster (kind, minikube): the resume
  # snapshots on an emptyDir (a session survives its container's restart, not its pod's).
  - target: {kind: Deployment, name: capsule-fusion}
    patch: |-
      apiVersion: apps/v1
      kind: Deployment
      metadata: {name: capsule-fusion}
      spec:
        template:
          spec:
            volumes:
              - name: resume
                persistentVolumeClaim: null
                emptyDir: {sizeLimit: 1Gi}
  - target: {kind: PersistentVolumeClaim, name: capsule-fusion-resume}
    patch: |-
      $patch: delete
      apiVersion: v1
      kind: PersistentVolumeClaim
      metadata: {name: capsule-fusion-resume}
