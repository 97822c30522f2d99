# The rlattack service: `kubectl apply -k deploy/k8s` (after creating the API-key secret, see
# docs/operations.md, "Scaling out"). Sharded evaluations against it: deploy/k8s/eval.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: rlattack
      app.kubernetes.io/part-of: rlattack
    includeSelectors: false
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: rlattack
    newTag: latest
