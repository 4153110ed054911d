# vlm: semantic proposals (the atlas backend by default; the gpu-vllm overlay
# points it at the vLLM model server). Its per-map atlases are rebuilt on demand.
# Reached only by the gateway, through the headless Service below (one DNS record per
# ready pod: the gateway balances its calls over them; docs/kubernetes.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vlm
  labels:
    app.kubernetes.io/name: vlm
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: vlm
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vlm
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: vlm
      containers:
        - name: vlm
          image: breathvl:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.vlm"]
          envFrom:
            - configMapRef:
                name: breathvl-config
          env:
            - name: BREATHVL_REDIS_PASSWORD_FILE
              value: /run/secrets/redis_password
            - name: BREATHVL_WORKERS
              value: "2"
            - name: OMP_NUM_THREADS
              value: "2"
            - name: XDG_CACHE_HOME
              value: /tmp/.cache
          ports:
            - name: grpc
              containerPort: 50054
            - name: metrics
              containerPort: 9100
          # grpc.health.v1, as compose's `python -m services.common.healthcheck 50054`
          startupProbe:
            grpc:
              port: 50054
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 24
          readinessProbe:
            grpc:
              port: 50054
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            grpc:
              port: 50054
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # leave DNS before the server stops, so the gateway stops picking this pod
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "500m"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 3Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: secrets
              mountPath: /run/secrets
              readOnly: true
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
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
---
# headless: DNS answers with every ready pod's address, for client-side balancing
apiVersion: v1
kind: Service
metadata:
  name: vlm
  labels:
    app.kubernetes.io/name: vlm
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: vlm
  ports:
    - name: grpc
      port: 50054
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: vlm
  labels:
    app.kubernetes.io/name: vlm
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: vlm
