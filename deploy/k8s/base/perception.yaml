# perception: depth and lumens/landmarks of each frame (CPU: shading or ONNX depth). Stateless.
# Reached only by the gateway, through the headless Service below (one DNS record per
# ready pod: the gateway balances its calls over them; docs/kubernetes.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: perception
  labels:
    app.kubernetes.io/name: perception
spec:
  # no `replicas`: the HorizontalPodAutoscaler below owns it (2 to 6)
  selector:
    matchLabels:
      app.kubernetes.io/name: perception
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: perception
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
              app.kubernetes.io/name: perception
      containers:
        - name: perception
          image: breathvl:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.perception"]
          envFrom:
            - configMapRef:
                name: breathvl-config
          env:
            - name: BREATHVL_WORKERS
              value: "4"
            - name: OMP_NUM_THREADS
              value: "2"
            - name: XDG_CACHE_HOME
              value: /tmp/.cache
          ports:
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9100
          # grpc.health.v1, as compose's `python -m services.common.healthcheck 50052`
          startupProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 24
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            grpc:
              port: 50052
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
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
---
# headless: DNS answers with every ready pod's address, for client-side balancing
apiVersion: v1
kind: Service
metadata:
  name: perception
  labels:
    app.kubernetes.io/name: perception
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: perception
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: perception
  labels:
    app.kubernetes.io/name: perception
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: perception
  minReplicas: 2
  maxReplicas: 6
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: perception
  labels:
    app.kubernetes.io/name: perception
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: perception
