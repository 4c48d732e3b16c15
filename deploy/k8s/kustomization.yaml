# kubectl apply -k deploy/k8s/ (after the Secret ppo-credentials exists: docs/DEPLOY.md).
# Point `images:` at the registry you pushed `make image`'s image to.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - learner.yaml
  - actors.yaml
images:
  - name: localhost/ppo-iox
    newTag: 0.1.0
