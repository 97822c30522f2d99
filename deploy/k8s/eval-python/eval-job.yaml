# N shards of the Python evaluator in the real Safety Gymnasium, one pod each: pod I runs
# `--shard I/N` of every row's episodes against the Service and writes /results/part-I.json.
# Keep `completions`, `parallelism` and the N in the command equal. The real environment steps at
# ≈ 300 steps/s per process, so a pod's --workers should match its CPU limit.
apiVersion: batch/v1
kind: Job
metadata:
  name: rlattack-eval-python
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 2
  maxFailedIndexes: 0
  ttlSecondsAfterFinished: 86400
  template:
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: shard
          image: rlattack-eval-python
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c"]
          args:
            - >-
              exec python -m rlattack_client.eval --url http://rlattack:8080
              --env SafetyRacecarCircle1-v0 --policy circle --attacks all
              --iterations 50,100 --budget-space normalized --action-scale 20,0.785
              --episodes 10 --seeds 3 --workers 2 --no-progress
              --shard "$SHARD/4" --json "/results/part-$SHARD.json"
          env:
            - name: SHARD
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
            - name: HOME
              value: /tmp
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 6Gi
          volumeMounts:
            - name: results
              mountPath: /results
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: rlattack-eval-python-results
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
