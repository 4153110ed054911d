# Redis: every airway map (by patient, versioned) and the QA job queue. One pod, AOF
# on a PersistentVolumeClaim (`--appendonly yes --appendfsync everysec`, no RDB
# snapshots), `requirepass` from the Secret breathvl-redis-password (never empty),
# protected mode on: what docker-compose.yml's redis does. A managed Redis instead:
# docs/kubernetes.md.
apiVersion: v1
kind: Service
metadata:
  name: redis
  labels:
    app.kubernetes.io/name: redis
spec:
  selector:
    app.kubernetes.io/name: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
# the StatefulSet's governing Service (stable pod names)
apiVersion: v1
kind: Service
metadata:
  name: redis-headless
  labels:
    app.kubernetes.io/name: redis
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: redis
  labels:
    app.kubernetes.io/name: redis
spec:
  serviceName: redis-headless
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: redis
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      terminationGracePeriodSeconds: 30
      securityContext:
        # the redis image's own user
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        fsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7.4.6
          # the password from the Secret, never empty (redis overwrites its command
          # line with its process title once started); as in docker-compose.yml
          command:
            - sh
            - -c
            - >-
              pw="$(cat /run/secrets/redis_password)";
              [ -n "$pw" ] || { echo "redis: the Secret breathvl-redis-password is empty" >&2; exit 1; };
              exec redis-server --requirepass "$pw" --protected-mode yes
              --appendonly yes --appendfsync everysec --save "" --dir /data
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["sh", "-c",
                        "REDISCLI_AUTH=\"$(cat /run/secrets/redis_password)\" redis-cli ping | grep -q PONG"]
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            exec:
              command: ["sh", "-c",
                        "REDISCLI_AUTH=\"$(cat /run/secrets/redis_password)\" redis-cli ping | grep -q PONG"]
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: redis-password
              mountPath: /run/secrets
              readOnly: true
      volumes:
        - name: redis-password
          secret:
            secretName: breathvl-redis-password
            defaultMode: 0440
            items:
              - key: password
                path: redis_password
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: redis
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
