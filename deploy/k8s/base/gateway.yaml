# The gateway: the gRPC Track stream (50051) and the REST API (8080), the one entry
# of the stack. Two replicas; each owns the Track sessions it holds.
#
# Rolling out: a gateway pod that is told to stop is first taken out of the Service
# (no new connection reaches it), then its preStop hook sleeps 30 s while its live
# Track streams and REST requests go on, and only then does it get SIGTERM. Sessions
# still open then end, and their clients resume them on another replica from the
# session's checkpoint in Redis (docs/kubernetes.md, "Rolling out a new version").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gateway
  labels:
    app.kubernetes.io/name: gateway
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: gateway
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gateway
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      # the preStop drain (30 s) plus the shutdown after SIGTERM (uvicorn, then the
      # gRPC server with 2 s of grace), with room to spare
      terminationGracePeriodSeconds: 45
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
              app.kubernetes.io/name: gateway
      containers:
        - name: gateway
          image: breathvl:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.gateway"]
          envFrom:
            - configMapRef:
                name: breathvl-config
          env:
            - name: BREATHVL_API_TOKEN_FILE
              value: /run/secrets/api_token
            - name: BREATHVL_REDIS_PASSWORD_FILE
              value: /run/secrets/redis_password
            - name: XDG_CACHE_HOME
              value: /tmp/.cache
          ports:
            - name: grpc
              containerPort: 50051
            - name: http
              containerPort: 8080
          # grpc.health.v1 on the Track port (no token needed); Kubernetes' own gRPC
          # probe, as compose's `python -m services.common.healthcheck 50051`
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 24
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "30"]
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "4"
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
          projected:
            defaultMode: 0440
            sources:
              - secret:
                  name: breathvl-api-token
                  items:
                    - key: api-token
                      path: api_token
              - secret:
                  name: breathvl-redis-password
                  items:
                    - key: password
                      path: redis_password
        - name: data
          persistentVolumeClaim:
            claimName: jobs-data
        # map uploads are parsed in a temporary folder; REST bodies spool here
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
---
# The entry from the hospital network: an L4 LoadBalancer for both ports (gRPC and
# REST), not an Ingress. Why: docs/kubernetes.md ("Reaching the gateway").
apiVersion: v1
kind: Service
metadata:
  name: gateway
  labels:
    app.kubernetes.io/name: gateway
spec:
  type: LoadBalancer
  selector:
    app.kubernetes.io/name: gateway
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: http
      port: 8080
      targetPort: http
      appProtocol: http
  # private address ranges only; narrow to the bronchoscopy suites' and QA desks'
  # segments in the site overlay
  loadBalancerSourceRanges:
    - 10.0.0.0/8
    - 172.16.0.0/12
    - 192.168.0.0/16
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: gateway
  labels:
    app.kubernetes.io/name: gateway
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: gateway
