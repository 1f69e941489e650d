# The capsule cluster without an environment: every Deployment, Service, NetworkPolicy,
# PodDisruptionBudget and HorizontalPodAutoscaler, no namespace, no transport security. Alone it
# does not run: a service refuses plaintext on 0.0.0.0 unless told CAPSULE_INSECURE, so apply an
# overlay (overlays/dev: plaintext; overlays/prod: TLS and bearer tokens).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs: {app.kubernetes.io/part-of: capsule}
resources:
  - preprocess.yaml
  - magloc.yaml
  - fusion.yaml
  - trainer.yaml
  - networkpolicy.yaml
  - pdb.yaml
  - hpa.yaml
# Every container names the image `capsule`; overlays set the registry and tag.
images:
  - name: capsule
    newName: capsule
    newTag: dev
