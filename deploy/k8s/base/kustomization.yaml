apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - preprocess.yaml
  - magloc.yaml
  - fusion.yaml
  - trainer.yaml
# Point every Deployment at your registry's image:
images:
  - name: capsule
    newName: capsule
    newTag: dev
