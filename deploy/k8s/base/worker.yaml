# The QA job worker (RQ, queue breathvl-jobs in Redis): tracks uploaded cases with the
# library in replay mode, in process, so it calls no other service; it needs Redis and
# the jobs-data volume it shares with the gateway. It has no port: its probes are
# compose's `python -m services.common.healthcheck --rq-worker` (a live worker of this
# pod registered in Redis), not gRPC ones.
#
# One replica (so no PodDisruptionBudget): a job whose worker dies is retried once by
# the next worker (docs/stack.md). More replicas share the queue; scale by hand.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: worker
  labels:
    app.kubernetes.io/name: worker
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: worker
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      # SIGTERM is RQ's warm shutdown: the running job is finished first. A job that
      # outlasts this is killed with the worker and retried once by the next one.
      terminationGracePeriodSeconds: 300
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: breathvl:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.worker"]
          envFrom:
            - configMapRef:
                name: breathvl-config
          env:
            - name: BREATHVL_REDIS_PASSWORD_FILE
              value: /run/secrets/redis_password
            - name: OMP_NUM_THREADS
              value: "2"
            - name: XDG_CACHE_HOME
              value: /tmp/.cache
          startupProbe:
            exec:
              command: ["python", "-m", "services.common.healthcheck", "--rq-worker"]
            periodSeconds: 5
            timeoutSeconds: 10
            failureThreshold: 24
          readinessProbe:
            exec:
              command: ["python", "-m", "services.common.healthcheck", "--rq-worker"]
            periodSeconds: 30
            timeoutSeconds: 10
            failureThreshold: 3
          livenessProbe:
            exec:
              command: ["python", "-m", "services.common.healthcheck", "--rq-worker"]
            periodSeconds: 30
            timeoutSeconds: 10
            failureThreshold: 5
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: secrets
              mountPath: /run/secrets
              readOnly: true
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: secrets
          secret:
            secretName: breathvl-redis-password
            defaultMode: 0440
            items:
              - key: password
                path: redis_password
        - name: data
          persistentVolumeClaim:
            claimName: jobs-data
        # matplotlib's config and cache (MPLCONFIGDIR=/tmp/matplotlib in the image)
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
