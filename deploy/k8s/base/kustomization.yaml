# BREATH-VL navigator on Kubernetes: what every site shares. Deploy an overlay
# (overlays/cpu or overlays/gpu-vllm) through a site overlay that holds the real
# secrets (site.example/); docs/kubernetes.md has the steps.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

# The namespace is created by hospital IT before the first apply (docs/kubernetes.md),
# not here: `kubectl delete -k` must never delete the namespace and Redis' volume.
namespace: breathvl

labels:
  - pairs:
      app.kubernetes.io/part-of: breathvl
    includeSelectors: false
    includeTemplates: true

resources:
  - redis.yaml
  - jobs-data.yaml
  - gateway.yaml
  - perception.yaml
  - registration.yaml
  - vlm.yaml
  - worker.yaml
  - networkpolicies.yaml

# One image for every Python service (deploy/Dockerfile), as in docker-compose.yml.
# A site pushes it to its registry and sets newName there (site.example/).
images:
  - name: breathvl
    newTag: 0.1.0

configMapGenerator:
  - name: breathvl-config
    envs:
      - config.env

# Placeholders, empty on purpose: applied as they are nothing starts (the gateway
# refuses an empty token, Redis an empty password). The site overlay replaces them
# with the files hospital IT writes (docs/kubernetes.md). The name gets a hash of
# the content, so a new secret rolls every pod that mounts it.
secretGenerator:
  - name: breathvl-api-token
    files:
      - api-token=secrets/api-token.placeholder
  - name: breathvl-redis-password
    files:
      - password=secrets/redis-password.placeholder
