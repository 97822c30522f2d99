# N shards of `racecar eval`, one pod each: pod I runs `--shard I/N` of the (cell, episode) work
# against the Service and writes /results/part-I.json. Full size (1000 episodes × 3 seeds):
# keep `completions`, `parallelism` and the N in the command equal.
apiVersion: batch/v1
kind: Job
metadata:
  name: rlattack-eval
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
          image: rlattack
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c"]
          args:
            - >-
              exec racecar eval --server http://rlattack:8080
              --episodes 1000 --seeds 3 --no-progress
              --shard "$SHARD/4" --json "/results/part-$SHARD.json"
          env:
            - name: SHARD
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 1Gi
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: rlattack-eval-results
