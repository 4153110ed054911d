# CPU-only sites that want a vision-language model: the model shipped in the package
# (make vlm, docs/vlm-model-card.md) served on CPU by `breathvl vlm serve` (the
# existing engine `transformers serve`; image breathvl-vlm, deploy/Dockerfile with
# VLM=1), and the vlm service using the `openai` semantic backend against it, as
# docker-compose.yml's vlm-cpu profile. Everything else as in the cpu overlay.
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

# the engine's image (the site overlay sets its registry as for breathvl)
images:
  - name: breathvl-vlm
    newTag: 0.1.0

configMapGenerator:
  - name: breathvl-config
    behavior: merge
    literals:
      - BREATHVL_SEMANTIC_BACKEND=openai
      - BREATHVL_VLM_BASE_URL=http://model-server.breathvl.svc.cluster.local:8000/v1
      # the first line of `breathvl vlm serve`: the shipped card's name and version
      - BREATHVL_VLM_MODEL=breathvl-vlm-1.0.0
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
