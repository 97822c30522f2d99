# After rlattack-eval has completed (`kubectl wait --for=condition=complete job/rlattack-eval`):
# `kubectl apply -f deploy/k8s/eval/merge-job.yaml` combines the parts into the report of one run.
apiVersion: batch/v1
kind: Job
metadata:
  name: rlattack-eval-merge
  labels:
    app.kubernetes.io/name: rlattack
    app.kubernetes.io/component: eval
spec:
  backoffLimit: 1
  ttlSecondsAfterFinished: 86400
  template:
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: merge
          image: rlattack:latest
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c"]
          args:
            - >-
              racecar merge /results/part-*.json --json /results/report.json
              --plots /results/plots > /results/report.md.tmp
              && mv /results/report.md.tmp /results/report.md
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 512Mi
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: rlattack-eval-results
