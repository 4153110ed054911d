# CPU-only sites: the whole stack on ordinary nodes. Perception on CPU (shading, or the
# shipped ONNX depth model with BREATHVL_DEPTH_BACKEND=onnx), the `atlas` semantic
# backend in the vlm service (no weights, no GPU). Deploy it through a site overlay
# that holds the real secrets: docs/kubernetes.md.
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

configMapGenerator:
  - name: breathvl-config
    behavior: merge
    literals:
      - BREATHVL_SEMANTIC_BACKEND=atlas
