# A hospital's own overlay: copy this folder to deploy/k8s/site/ (ignored by git),
# write the two secret files into site/secrets/, adjust what is marked below, then
#   kubectl apply -k deploy/k8s/site
# docs/kubernetes.md has the whole procedure.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: breathvl

resources:
  - ../overlays/cpu          # or ../overlays/cpu-vlm, ../overlays/gpu-vllm

# the real secrets, replacing the base's empty placeholders
secretGenerator:
  - name: breathvl-api-token
    behavior: replace
    files:
      - api-token=secrets/api-token
  - name: breathvl-redis-password
    behavior: replace
    files:
      - password=secrets/redis-password

# the image as pushed to the hospital's registry (built from deploy/Dockerfile)
images:
  - name: breathvl
    newName: registry.hospital.example/breathvl
    newTag: 0.1.0
  # with overlays/cpu-vlm: the engine's image too (deploy/Dockerfile with VLM=1)
  # - name: breathvl-vlm
  #   newName: registry.hospital.example/breathvl-vlm
  #   newTag: 0.1.0

# patches:
#   # the storage class of the shared job volume (it must offer ReadWriteMany)
#   - target: {kind: PersistentVolumeClaim, name: jobs-data}
#     patch: |-
#       - op: add
#         path: /spec/storageClassName
#         value: nfs-client
#   # only the bronchoscopy suites' and QA desks' segment may reach the gateway
#   - target: {kind: Service, name: gateway}
#     patch: |-
#       - op: replace
#         path: /spec/loadBalancerSourceRanges
#         value: ["10.20.30.0/24"]
#   # more gateways (each holds BREATHVL_MAX_SESSIONS Track sessions)
#   - target: {kind: Deployment, name: gateway}
#     patch: |-
#       - op: replace
#         path: /spec/replicas
#         value: 3
