# Sizing (measured, docs/operations.md, "Scaling out" and results/unread-answers-2026-12-18.md): the six bundled
# policies take ~12 MB resident and a server under the 2-minute soak peaked at 22 MB. The worst case
# is bounded by the flags below: policies ≤ --max-policy-memory (256 Mi), request bodies in flight ≤
# --max-body-memory (64 Mi), parsing on the 2 workers ≤ 2 × ~8 × --max-body-bytes (16 Mi), answers not
# yet sent ≤ --max-response-memory (64 Mi), and per connection (≤ 128) hyper's write queue
# (≤ 256 KiB) plus the kernel's send buffer (≤ 2 × 128 KiB, counted in the pod's memory): ~704 Mi
# < 768 Mi. Measured with these flags, 120 clients that never read 6 MB answers: RSS peak 142 MB,
# kernel TCP memory peak 8.5-43 MB, all of it returned at the 30 s write timeout.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rlattack
  labels:
    app.kubernetes.io/name: rlattack
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: rlattack
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rlattack
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Longer than --shutdown-grace (20 s) plus the preStop pause, so SIGTERM's bounded drain
      # always finishes before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 40
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      initContainers:
        # Policies come from a volume: this copies the image's bundled ones; replace it with
        # whatever fetches yours (object storage, a registry) into /policies.
        - name: policies
          image: rlattack
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c", "cp /app/policies/*.safetensors /policies/"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: 50m
              memory: 32Mi
            limits:
              cpu: 200m
              memory: 64Mi
          volumeMounts:
            - name: policies
              mountPath: /policies
      containers:
        - name: rlattack
          image: rlattack
          imagePullPolicy: IfNotPresent
          args:
            - --host=0.0.0.0
            - --port=8080
            - --policy-dir=/policies
            - --api-key-file=/etc/rlattack/api-key
            # As many engine workers as CPUs of the limit; one thread per request.
            - --workers=2
            - --attack-threads=1
            - --max-concurrent=8
            - --max-policy-memory=268435456
            - --max-body-memory=67108864
            - --max-response-memory=67108864
            - --max-connections=128
            - --shutdown-grace=20
            - --log-format=json
          env:
            - name: RAYON_NUM_THREADS
              value: "1"
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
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
              memory: 768Mi
          startupProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # Let the endpoints controller take the pod out of the Service before SIGTERM.
            preStop:
              sleep:
                seconds: 5
          volumeMounts:
            - name: policies
              mountPath: /policies
              readOnly: true
            - name: api-key
              mountPath: /etc/rlattack
              readOnly: true
      volumes:
        - name: policies
          emptyDir:
            sizeLimit: 256Mi
        - name: api-key
          secret:
            secretName: rlattack-api-key
            # Group-readable: the kubelet gives the files the pod's fsGroup (10001), the user the
            # server runs as; nobody else can read the key.
            defaultMode: 0440
