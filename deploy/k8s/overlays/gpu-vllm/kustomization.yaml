# Sites with a GPU node pool: BREA-VL (the hospital's fine-tuned checkpoint) served by
# vLLM (an OpenAI-compatible server, image vllm/vllm-openai at a pinned tag) on one
# GPU, and the vlm service using the `openai` semantic backend against it
# (docs/openai-backend.md). Everything else as in the cpu overlay. Needs the NVIDIA
# device plugin (or GPU operator) and the checkpoint on the PVC brea-vl-model:
# docs/kubernetes.md ("The GPU overlay").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

# the base's namespace and label, for what this overlay adds too
namespace: breathvl
labels:
  - pairs:
      app.kubernetes.io/part-of: breathvl
    includeSelectors: false
    includeTemplates: true

resources:
  - ../../base
  - model-server.yaml
  - networkpolicies.yaml

configMapGenerator:
  - name: breathvl-config
    behavior: merge
    literals:
      - BREATHVL_SEMANTIC_BACKEND=openai
      - BREATHVL_VLM_BASE_URL=http://model-server.breathvl.svc.cluster.local:8000/v1
      # vLLM's --served-model-name (model-server.yaml); GET /v1/models lists it
      - BREATHVL_VLM_MODEL=brea-vl
      - BREATHVL_VLM_TIMEOUT_S=5

patches:
  # the vlm service only forwards frames to the model server now: no atlas to build
  - patch: |-
      apiVersion: apps/v1
      kind: Deployment
      metadata:
        name: vlm
      spec:
        template:
          spec:
            containers:
              - name: vlm
                env:
                  - name: OMP_NUM_THREADS
                    value: "1"
                resources:
                  requests:
                    cpu: 250m
                    memory: 512Mi
                  limits:
                    cpu: "1"
                    memory: 2Gi
