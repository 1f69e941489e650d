# Production: TLS on every service (mutual TLS from fusion to preprocess and magloc), bearer
# tokens on every call but health, the base's replica counts and autoscalers.
#   kubectl apply -k deploy/k8s/overlays/prod
# The Secrets it mounts are not in git; create them first (deploy/README.md, "Secrets"):
#   capsule-tls                      tls.crt, tls.key, ca.crt  every service's certificate
#   capsule-fusion-client-tls        tls.crt, tls.key          fusion's client certificate
#   capsule-auth-tokens              tokens                    the token file (hashes only)
#   capsule-fusion-downstream-token  token                     fusion's token for preprocess/magloc
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: capsule-prod
resources:
  - namespace.yaml
  - ../../base
images:
  # Pin what you deploy: your registry's name and a digest (digest: sha256:...).
  - name: capsule
    newName: capsule
    newTag: prod
patches:
  # Every service: TLS with the shared server certificate, bearer tokens from the token file.
  # Secrets are mounted as directories (no subPath), so a rotated Secret reaches the files and
  # the services reload them (CAPSULE_RELOAD_INTERVAL_MS, 10 s by default).
  - target: {kind: Deployment, labelSelector: app.kubernetes.io/part-of=capsule}
    path: tls-and-tokens.yaml
  # Native gRPC probes speak plaintext; these servers speak TLS only.
  - target: {kind: Deployment, labelSelector: app.kubernetes.io/part-of=capsule}
    path: probes.yaml
  - path: fusion.yaml
  - path: downstream.yaml
