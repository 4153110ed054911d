# The model server on CPU: `breathvl vlm serve` (transformers serve, float32, 2
# threads) on the model shipped in the image, the command of docker-compose.yml's
# vlm-engine service. Only the vlm service reaches it (networkpolicies.yaml); it
# reaches nothing (HF_HUB_OFFLINE=1: nothing is downloaded).
#
# Named model-server as in the gpu-vllm overlay, so the vlm service's configuration
# and network policies are the same for both.
apiVersion: v1
kind: Service
metadata:
  name: model-server
  labels:
    app.kubernetes.io/name: model-server
spec:
  selector:
    app.kubernetes.io/name: model-server
  ports:
    - name: http
      port: 8000
      targetPort: http
      appProtocol: http
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: model-server
  labels:
    app.kubernetes.io/name: model-server
spec:
  # one replica is enough for a few scopes (about 7 answers a second on 2 cores,
  # docs/vlm-model-card.md); while it restarts (seconds) the vlm service rejects
  # proposals and tracking goes on without them
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: model-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: model-server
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
      containers:
        - name: engine
          image: breathvl-vlm:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["breathvl", "vlm", "serve"]
          args: ["--host", "0.0.0.0", "--port", "8000", "--threads", "2"]
          env:
            - name: HF_HUB_OFFLINE
              value: "1"
            # not root, read-only root: the engine's folder (a link to the model) and
            # every cache go to the writable /tmp
            - name: HOME
              value: /tmp
            - name: TMPDIR
              value: /tmp
            - name: XDG_CACHE_HOME
              value: /tmp/.cache
            - name: HF_HOME
              value: /tmp/huggingface
          ports:
            - name: http
              containerPort: 8000
          # the model loads in seconds; a busy node may take a minute
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 36
          readinessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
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
            - name: tmp
              mountPath: /tmp
            # the engine's processes share memory (multiprocessing queues)
            - name: dshm
              mountPath: /dev/shm
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: 256Mi
