# The model server: vLLM serving the BREA-VL checkpoint on one GPU of the GPU node pool,
# with the command of docs/openai-backend.md and docker-compose.yml's `vllm` service.
# Only the vlm service reaches it (networkpolicies.yaml); it reaches nothing (the
# checkpoint is local, HF_HUB_OFFLINE=1: nothing is downloaded).
#
# Named model-server, not vllm: Kubernetes' service links would give every pod of the
# namespace VLLM_PORT=tcp://..., which vLLM reads as its own port setting (the links
# are off here anyway, enableServiceLinks: false).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: brea-vl-model
  labels:
    app.kubernetes.io/name: model-server
spec:
  # filled once with the checkpoint folder (config.json, safetensors, tokenizer,
  # InternVL's modelling code) and then mounted read-only: docs/kubernetes.md
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
---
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
  # one GPU, one replica (so no PodDisruptionBudget). Recreate: a rolling update would
  # need a second GPU; while it restarts (minutes) the vlm service rejects proposals
  # and tracking goes on without them.
  replicas: 1
  strategy:
    type: Recreate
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
      terminationGracePeriodSeconds: 60
      # the GPU node pool: the label the NVIDIA GPU operator / feature discovery sets,
      # and the usual taint of GPU nodes; change both to the site's pool in the site
      # overlay (e.g. cloud.google.com/gke-accelerator, a pool label of your own)
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: vllm
          image: vllm/vllm-openai:v0.11.0
          imagePullPolicy: IfNotPresent
          command: ["vllm", "serve"]
          args:
            - /models/brea-vl
            - --served-model-name
            - brea-vl
            - --host
            - 0.0.0.0
            - --port
            - "8000"
            - --trust-remote-code
            - --dtype
            - bfloat16
            - --max-model-len
            - "4096"
            - --limit-mm-per-prompt
            - '{"image": 1, "video": 0}'
            - --structured-outputs-config.backend
            - xgrammar
            # the GPU is this pod's alone (compose shares it with perception-gpu: 0.5)
            - --gpu-memory-utilization
            - "0.9"
          env:
            - name: HF_HUB_OFFLINE
              value: "1"
            - name: TRANSFORMERS_OFFLINE
              value: "1"
            - name: VLLM_NO_USAGE_STATS
              value: "1"
            - name: DO_NOT_TRACK
              value: "1"
            # not root: every cache (vLLM, torch.compile, Triton, FlashInfer, Hugging
            # Face) goes to the writable /cache; USER because uid 10001 has no passwd
            # entry (getpass.getuser() would fail)
            - name: HOME
              value: /cache
            - name: USER
              value: vllm
            - name: XDG_CACHE_HOME
              value: /cache/.cache
            - name: HF_HOME
              value: /cache/huggingface
            - name: VLLM_CACHE_ROOT
              value: /cache/vllm
            - name: TRITON_CACHE_DIR
              value: /cache/triton
            - name: TORCHINDUCTOR_CACHE_DIR
              value: /cache/torchinductor
          ports:
            - name: http
              containerPort: 8000
          # loading and CUDA-graph capture take minutes: up to 10 (compose: start_period 600s)
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 60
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
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "8"
              memory: 32Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: model
              mountPath: /models/brea-vl
              readOnly: true
            - name: cache
              mountPath: /cache
            - name: tmp
              mountPath: /tmp
            # PyTorch's shared memory between vLLM's processes (compose: shm_size 4gb)
            - name: dshm
              mountPath: /dev/shm
      volumes:
        - name: model
          persistentVolumeClaim:
            claimName: brea-vl-model
            readOnly: true
        - name: cache
          emptyDir:
            sizeLimit: 20Gi
        - name: tmp
          emptyDir:
            sizeLimit: 10Gi
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: 4Gi
