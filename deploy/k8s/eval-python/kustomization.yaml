# A sharded Python evaluation (the real Safety Gymnasium) against the rlattack Service:
# `kubectl apply -k deploy/k8s/eval-python`, then, once the Indexed Job has completed, the merge
# Job (docs/operations.md, "Scaling out").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: rlattack
      app.kubernetes.io/component: eval-python
    includeSelectors: false
resources:
  - results-pvc.yaml
  - eval-job.yaml
images:
  - name: rlattack-eval-python
    newTag: latest
